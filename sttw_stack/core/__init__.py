"""The ground floor: messages (type -> topic -> schema), vehicle parameters, the injected clock,
errors, file writing, actuator limits, sensor-noise figures and running statistics.

Imports nothing above itself (no CasADi, no MuJoCo, no hardware libraries).
"""

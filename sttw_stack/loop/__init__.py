"""The control loop and what it is made of: the interfaces its parts implement (VehicleIO,
estimator, controller, sink), :class:`~sttw_stack.loop.control_loop.ControlLoop`, the failsafe
ladder, the Estop and real-time scheduling.
"""

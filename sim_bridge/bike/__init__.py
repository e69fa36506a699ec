"""The emulated hardware: ODrive nodes on CAN, a flight controller on MAVLink, their noise and
faults, and the virtual bike process that speaks only their frames.
"""

"""ODrive motor controllers over CAN (the CAN Simple protocol): the vendor's DBC, the codec and
one axis's state machine.
"""

"""The MuJoCo plant: MJCF from the vehicle parameters, the tyre, floors, the IMU site, truth,
and the in-process simulator back-end.
"""

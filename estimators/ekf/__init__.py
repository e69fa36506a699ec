"""The extended Kalman filter on the drift model: the filter, its process model and its
measurement sources.
"""

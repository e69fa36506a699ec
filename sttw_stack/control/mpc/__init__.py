"""The drift NMPC (paper Sec. IV): the optimal control problem, its RTI solvers, the references
from NDESA/ADESA and the fallbacks.
"""

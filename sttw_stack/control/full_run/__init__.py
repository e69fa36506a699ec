"""A whole run from rest: the supervisor's phases (launch, balance, entry, drift, exit, stop),
the balance controller and the entry and exit plans.
"""

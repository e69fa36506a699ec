"""Experiments on top of the stack: named scenarios, the fault suite, comparisons with the
paper and the model's fidelity against MuJoCo.
"""

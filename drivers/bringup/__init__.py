"""Bring-up of a robot: the listening check (``sttw check``) and the pre-arm checks."""

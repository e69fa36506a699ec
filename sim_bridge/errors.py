"""The sim_bridge's user-mistake exception (a :class:`~sttw_stack.core.errors.UserError`)."""

from sttw_stack.core.errors import UserError


class SimConfigError(UserError):
    """A refused floor, actuator limit or simulator option; the message names the input.

    Subclasses ``ValueError`` (through UserError), so callers that catch ValueError still do.
    """

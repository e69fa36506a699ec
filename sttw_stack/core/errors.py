"""The one exception type for user mistakes.

Anything a user can get wrong (a bad parameter file, an impossible target, a bad flag)
raises a subclass of :class:`UserError` with a one-line message that names the input and
what was expected. The CLI prints it on one line and exits with code 2; a traceback is
reserved for bugs.
"""


class UserError(ValueError):
    """A user mistake; ``str(err)`` is one line naming the input and what was expected."""

"""The one exception type for mistakes a user can make."""


class UserError(Exception):
    """A bad value, file or setting: the CLI prints its message as one line and exits 2."""

"""User-facing errors: one line, non-zero exit, no traceback."""


class UserError(Exception):
    """Bad input.  ``str(err)`` is the one line shown to the user (file, key, value)."""

    exit_code = 2

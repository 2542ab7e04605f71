"""User-facing errors: one line, non-zero exit, no traceback."""


class UserError(Exception):
    """Bad input.  ``str(err)`` is the one line shown to the user (file, key, value)."""

    exit_code = 2


class CheckpointDamaged(UserError):
    """A checkpoint that does not read back whole (truncated, zero bytes, flipped bytes, a
    checksum that does not match).  A sweep starts such a run afresh."""

    def __init__(self, path, why: str):
        super().__init__(f"checkpoint {path} is damaged ({why}): start again with --force or delete it")
        self.path = path

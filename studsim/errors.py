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


class Terminated(BaseException):
    """SIGTERM or SIGHUP, raised where the process is: the run's folders are left as a kill
    leaves them (the last checkpoint kept, the lock released), with one line instead of silence."""

    def __init__(self, signum: int = 15):
        super().__init__(signum)
        self.signum = signum


def stop_in_chain(e: BaseException):
    """The stop (:class:`Terminated` or KeyboardInterrupt) that is ``e`` or among its causes and
    contexts, else None.  A signal whose handler runs while a Numba kernel calls back into Python
    (to unpickle a constant) surfaces as that kernel's SystemError with the stop as its cause."""
    seen = set()
    while e is not None and id(e) not in seen:
        if isinstance(e, (Terminated, KeyboardInterrupt)):
            return e
        seen.add(id(e))
        e = e.__cause__ or e.__context__
    return None

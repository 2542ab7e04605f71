"""A run's output folder: what a run may write, one writer at a time, a publish that
survives a kill at any instant.

The guarantees (tested in ``tests/test_reliability.py``):

- **A run writes only into folders that are its own.**  ``<out>`` must be absent, empty,
  or an earlier run's folder (it holds the marker file :data:`MARKER`, or is a run folder
  of an older version: ``summary.json`` and ``config.resolved.toml`` beside only the
  kinds of files a run writes).  Anything else is refused before any work, naming what is
  there; ``--force`` replaces only a run folder.  The same holds for the staging folder
  ``<out>.partial`` and the aside folder ``<out>.old``.
- **One writer per folder.**  ``<out>.lock`` is held with an exclusive ``flock`` for the
  run's life (released by the kernel when the process dies, so a killed run leaves no
  stale lock behind it); a second run into the same ``<out>`` is refused with the PID and
  host of the first.
- **The publish is recoverable.**  A finished run's staging folder is marked finished
  (the marker's ``state``), the earlier ``<out>`` is renamed to ``<out>.old``, the
  staging folder renamed to ``<out>``, ``<out>.old`` removed.  Each step is one rename;
  whichever instant a kill hits, the next run or ``--resume`` into ``<out>`` finds the
  folders in one of four states and completes the publish (:func:`recover`): a finished
  run is never stranded and an earlier one never lost before its successor is in place.

The environment variable ``STUDSIM_CRASH_AT=<point>`` ends the process at a named point
(:func:`crash_point`) the way a kill would; the tests use it to kill a publish at every step.
"""
from __future__ import annotations

import errno
import fcntl
import json
import os
import shutil
import signal
import socket
import time
from pathlib import Path

from .. import __version__
from ..errors import UserError

#: the file that makes a folder a studsim run's own
MARKER = ".studsim-run.json"
#: what an older version's run folder may hold besides summary.json and config.resolved.toml
_RUN_FILE_SUFFIXES = (".csv", ".png", ".json", ".npz", ".toml", ".pkl", ".gif", ".pvd", ".vtu", ".tmp", ".log")
_RUN_DIRS = ("fields", "frames")


def crash_point(name: str):
    """Kill the process here (SIGKILL: no clean-up, as ``kill -9``) when ``STUDSIM_CRASH_AT``
    names this point: the tests' kill at an exact instant."""
    if os.environ.get("STUDSIM_CRASH_AT") == name:
        os.kill(os.getpid(), signal.SIGKILL)


def staging_of(out: Path) -> Path:
    return out.with_name(out.name + ".partial")


def aside_of(out: Path) -> Path:
    return out.with_name(out.name + ".old")


def lock_of(out: Path) -> Path:
    return out.with_name(out.name + ".lock")


def read_marker(folder: Path) -> dict | None:
    """The marker of ``folder`` as a dict, or None when there is none (or it does not read)."""
    try:
        return json.loads((folder / MARKER).read_text())
    except (OSError, ValueError):
        return None


def write_marker(folder: Path, state: str, case=None):
    from .outputs import atomic_write_json
    old = read_marker(folder) or {}
    m = {"tool": "studsim", "version": __version__, "state": state, "case": case if case is not None else old.get("case"),
         "created": old.get("created", time.strftime("%Y-%m-%dT%H:%M:%S%z")), "host": socket.gethostname(),
         "pid": os.getpid()}
    atomic_write_json(folder / MARKER, m)


def is_finished_staging(folder: Path) -> bool:
    m = read_marker(folder)
    return bool(m and m.get("tool") == "studsim" and m.get("state") == "finished" and (folder / "summary.json").is_file())


def _legacy_run(folder: Path) -> bool:
    """A run folder of a version before the marker: summary.json and config.resolved.toml
    and nothing a run does not write."""
    if not ((folder / "summary.json").is_file() and (folder / "config.resolved.toml").is_file()):
        return False
    for p in folder.iterdir():
        if p.is_dir():
            if p.name not in _RUN_DIRS:
                return False
        elif not p.name.endswith(_RUN_FILE_SUFFIXES):
            return False
    return True


def _legacy_staging(folder: Path) -> bool:
    """An older version's staging folder: a config.resolved.toml (and perhaps a checkpoint)
    and only what a run writes."""
    if not (folder / "config.resolved.toml").is_file():
        return False
    return all((p.is_dir() and p.name in _RUN_DIRS) or (p.is_file() and p.name.endswith(_RUN_FILE_SUFFIXES))
               for p in folder.iterdir())


def classify(folder: Path) -> str:
    """``absent``, ``empty``, ``run`` (a studsim run's folder, finished or not), ``file`` (not
    a folder), ``link`` (a symbolic link), or ``foreign`` (a folder with things studsim did
    not write)."""
    if not os.path.lexists(folder):
        return "absent"
    if folder.is_symlink():
        return "link"
    if not folder.is_dir():
        return "file"
    try:
        entries = list(folder.iterdir())
    except OSError as e:
        raise UserError(f"{folder}: cannot read the folder ({e.strerror})") from None
    if not entries:
        return "empty"
    m = read_marker(folder)
    if m and m.get("tool") == "studsim":
        return "run"
    if _legacy_run(folder) or _legacy_staging(folder):
        return "run"
    return "foreign"


def _describe(folder: Path, n: int = 4) -> str:
    try:
        names = sorted(p.name + ("/" if p.is_dir() else "") for p in folder.iterdir())
    except OSError:
        return "?"
    more = f" and {len(names) - n} more" if len(names) > n else ""
    return ", ".join(names[:n]) + more


def _refuse_foreign(folder: Path, what: str):
    kind = classify(folder)
    if kind == "file":
        raise UserError(f"{folder}: is a file, not a folder; choose another {what}")
    if kind == "link":
        raise UserError(f"{folder}: is a symbolic link; give the folder it points to ({os.path.realpath(folder)})")
    if kind == "foreign":
        raise UserError(f"{folder}: holds files that studsim did not write ({_describe(folder)}); "
                        f"choose a new or empty folder as {what}")
    return kind


def _check_parents(out: Path):
    for p in out.parents:
        if os.path.lexists(p):
            if not p.is_dir():
                raise UserError(f"{out}: its parent {p} is a file, not a folder")
            break


class RunLock:
    """``<out>.lock``, held with an exclusive ``flock`` for the run's life; the file names the
    holder's PID and host (for the message a second run gets)."""

    def __init__(self, out: Path):
        self.path = lock_of(out)
        self.fd = None

    def acquire(self):
        while True:
            try:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            except OSError as e:
                raise UserError(f"{self.path}: cannot create the run's lock file ({e.strerror})") from None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as e:
                os.close(fd)
                if e.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                    raise UserError(f"{self.path}: cannot lock ({e.strerror})") from None
                holder = self._holder()
                raise UserError(f"{self.path.with_suffix('')}: another run is writing there ({holder}); "
                                "wait for it or choose another --out") from None
            # the file may have been removed by the previous holder between open and flock
            try:
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if not same:
                os.close(fd)
                continue
            os.ftruncate(fd, 0)
            os.write(fd, json.dumps({"pid": os.getpid(), "host": socket.gethostname(),
                                     "since": time.strftime("%Y-%m-%dT%H:%M:%S%z")}).encode())
            self.fd = fd
            return self

    def _holder(self) -> str:
        try:
            d = json.loads(self.path.read_text())
            return f"PID {d['pid']} on {d['host']} since {d['since']}"
        except (OSError, ValueError, KeyError):
            return "a process that holds its lock"

    def release(self):
        if self.fd is not None:
            try:
                self.path.unlink(missing_ok=True)
            finally:
                os.close(self.fd)
                self.fd = None


def recover(out: Path) -> str | None:
    """Complete a publish that a kill interrupted (call with the lock held).  Returns what
    was done, or None when there was nothing to do.

    States (S = ``<out>.partial`` marked finished, O = ``<out>``, D = ``<out>.old``):
    S and O: killed before the earlier run was moved aside -> publish; S, no O: killed
    between the two renames -> move S in; no S, D and O: killed before D was removed ->
    remove D; no S, D, no O: D is the only copy -> move it back."""
    staging, old = staging_of(out), aside_of(out)
    s_done = staging.is_dir() and is_finished_staging(staging)
    if s_done:
        publish(staging, out)
        return f"{out}: finished the publish of a run that was stopped while publishing"
    if os.path.lexists(old):
        kind = _refuse_foreign(old, "--out")
        if os.path.lexists(out) or kind == "empty":
            _remove(old, kind)
            return None
        os.replace(old, out)
        return f"{out}: restored the earlier run from {old.name}"
    return None


def _remove(folder: Path, kind: str):
    """Remove a folder that is a run's own (``run``) or empty; anything else stays."""
    if kind == "run":
        shutil.rmtree(folder)
    elif kind == "empty":
        os.rmdir(folder)


def publish(staging: Path, out: Path):
    """Swap the finished staging folder in for ``out`` in recoverable steps (see the module)."""
    old = aside_of(out)
    if not is_finished_staging(staging):
        write_marker(staging, "finished")
    crash_point("publish:marked")
    if os.path.lexists(old):
        _remove(old, _refuse_foreign(old, "--out"))
    if os.path.lexists(out):
        os.replace(out, old)
    crash_point("publish:aside")
    os.replace(staging, out)
    crash_point("publish:in")
    if os.path.lexists(old):
        _remove(old, classify(old))


class RunFolder:
    """The output folder of one run, as a context manager: takes the lock, completes an
    interrupted publish, checks what is at ``out`` and prepares the staging folder
    (:attr:`staging`); :meth:`publish` puts the finished run in place; leaving releases the
    lock.  ``finished`` is true when ``resume`` found the run already published."""

    def __init__(self, out, force: bool = False, resume: bool = False, case=None, log=None):
        self.out = Path(os.path.abspath(out))
        self.force, self.resume, self.case = force, resume, case
        self.log = log or (lambda msg: None)
        self.staging = staging_of(self.out)
        self.lock = RunLock(self.out)
        self.finished = False

    def __enter__(self):
        out = self.out
        if out.name in ("", ".", ".."):
            raise UserError(f"{out}: not a usable output folder")
        _check_parents(out)
        kind = _refuse_foreign(out, "--out")
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise UserError(f"{out.parent}: cannot create the folder ({e.strerror})") from None
        self.lock.acquire()
        try:
            self._prepare(kind)
        except BaseException:
            self.lock.release()
            raise
        return self

    def _prepare(self, kind):
        out, staging = self.out, self.staging
        if os.path.lexists(staging):
            _refuse_foreign(staging, "--out")
        done = recover(out)
        if done:
            self.log(done)
            kind = classify(out)
        if self.resume:
            if (staging / "checkpoint.npz").is_file():
                return
            if kind == "run" and (out / "summary.json").is_file():
                self.finished = True
                return
            raise UserError(f"{staging}: no checkpoint to resume from")
        if kind == "run" and (out / "summary.json").is_file() and not self.force:
            raise UserError(f"{out}: holds the outputs of an earlier run; use --force to replace them")
        if os.path.lexists(staging):
            shutil.rmtree(staging)
        try:
            staging.mkdir()
        except OSError as e:
            raise UserError(f"{staging}: cannot create the folder ({e.strerror})") from None
        write_marker(staging, "running", None if self.case is None else str(self.case))

    def publish(self):
        publish(self.staging, self.out)

    def __exit__(self, *exc):
        self.lock.release()
        return False

"""A run's output folder: what a run may write, one writer at a time, a publish that
survives a kill at any instant.

The guarantees (tested in ``tests/test_reliability.py``):

- **A run writes, renames and deletes only what it can prove it wrote.**  ``<out>`` must be
  absent, empty, or an earlier run's folder: it holds the marker file :data:`MARKER` with
  that run's identity (``run_id``) and the list of the files the run wrote (``files``), and
  nothing else (beside the ``render/`` pictures ``studsim render`` adds); a run folder of an
  older version, without the list, may hold only the file names a run writes.  Anything else,
  a user's notes inside a run folder among them, is refused before any work, naming what is
  there; ``--force`` replaces only a run folder so proved.  The staging folder
  ``<out>.partial`` is used only when its marker says it is a run's.  The earlier run is moved
  aside under a name made of its own identity (``.<out>.studsim-aside-<run_id>``), never under
  a name a user might give a folder (``<out>.old`` is the user's).
- **One writer per folder.**  ``<out>.lock`` is held with an exclusive ``flock`` for the
  run's life (released by the kernel when the process dies, so a killed run leaves no
  stale lock behind it); a second run into the same ``<out>`` is refused with the PID and
  host of the first.  A ``<out>.lock`` that is a symbolic link, or a file that is not a
  studsim lock, is refused, never followed, truncated or removed.
- **The publish is recoverable.**  A finished run's staging folder is marked finished
  (the marker's ``state``, its ``files``, and in ``replaces`` the identity of the earlier
  run at ``<out>``), the earlier ``<out>`` is renamed aside, the staging folder renamed to
  ``<out>``, the aside folder removed.  Each step is one rename; whichever instant a kill
  hits, the next run or ``--resume`` into ``<out>`` finds the folders in one of four states
  and completes the publish (:func:`recover`): a finished run is never stranded and an
  earlier one never lost before its successor is in place.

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
import uuid
from pathlib import Path

from ..version import __version__
from ..errors import UserError

#: the file that makes a folder a studsim run's own
MARKER = ".studsim-run.json"
#: the files a run writes at the top of its folder (an older version's run folder, which has
#: no list of its files, may hold only these, and its fields/ and render/ folders)
RUN_FILE_NAMES = frozenset({
    "summary.json", "config.resolved.toml", "timeseries.csv", "run.log", "rotate.png", "push.png",
    "coupling.csv", "coupling.png", "fem_fields.csv", "fem_displacement.npz", "spheres.csv", "pile.png",
    "checkpoint.npz", "settle_checkpoint.npz", "driver_state.pkl", "progress.json"})
#: what studsim writes into a finished run's folder after it is published (a sweep's record of the run)
ADDED_AFTER = frozenset({"sweep_run.json"})
#: the folders a run (fields/) or ``studsim render`` (render/) writes, and what they may hold
RUN_DIRS = {"fields": (".pvd", ".vtu", ".vtp", ".vtm", ".tmp"), "render": (".png", ".gif", ".tmp")}


def crash_point(name: str):
    """Kill the process here (SIGKILL: no clean-up, as ``kill -9``) when ``STUDSIM_CRASH_AT``
    names this point: the tests' kill at an exact instant."""
    at = os.environ.get("STUDSIM_CRASH_AT", "")
    if at == name:
        os.kill(os.getpid(), signal.SIGKILL)
    if at.startswith(name + ":"):  # "<point>:<n>": the n-th time the point is reached
        _CRASH_COUNT[name] = _CRASH_COUNT.get(name, 0) + 1
        if str(_CRASH_COUNT[name]) == at[len(name) + 1:]:
            os.kill(os.getpid(), signal.SIGKILL)


_CRASH_COUNT: dict[str, int] = {}


def staging_of(out: Path) -> Path:
    return out.with_name(out.name + ".partial")


def lock_of(out: Path) -> Path:
    return out.with_name(out.name + ".lock")


def read_marker(folder: Path) -> dict | None:
    """The marker of ``folder`` as a dict, or None when there is none (or it does not read)."""
    try:
        return json.loads((folder / MARKER).read_text())
    except (OSError, ValueError):
        return None


def write_marker(folder: Path, state: str, case=None, **extra):
    """Write the marker of ``folder`` (a run's staging folder or output): the tool, version,
    ``state``, case, a ``run_id`` made once per run, and ``extra`` keys (``files``,
    ``replaces``); the keys of an earlier marker of the same run are kept."""
    from .outputs import atomic_write_json
    old = read_marker(folder) or {}
    m = {**old, "tool": "studsim", "version": __version__, "state": state,
         "case": case if case is not None else old.get("case"),
         "created": old.get("created", time.strftime("%Y-%m-%dT%H:%M:%S%z")), "host": socket.gethostname(),
         "pid": os.getpid(), "run_id": old.get("run_id") or uuid.uuid4().hex, **extra}
    atomic_write_json(folder / MARKER, m)


def run_files(folder: Path) -> list[str]:
    """Every file under ``folder`` but its marker, as sorted relative POSIX paths."""
    out = []
    for root, _, names in os.walk(folder):
        rel = Path(root).relative_to(folder)
        for n in names:
            p = (rel / n).as_posix()
            if p != MARKER:
                out.append(p)
    return sorted(out)


def aside_of(out: Path, run_id: str) -> Path:
    """Where the publish moves the earlier run ``run_id`` at ``out`` while the new one goes in:
    a hidden name made of its identity, which no user folder has."""
    return out.with_name(f".{out.name}.studsim-aside-{run_id}")


def _unproved(folder: Path, m: dict | None) -> list[str]:
    """The entries of a run-looking ``folder`` that it cannot prove a run wrote (empty: all
    proved): with the marker's file list, whatever is not on it (render/ pictures allowed);
    without one (an older version's finished run, a staging folder), whatever is not among the
    names a run writes."""
    listed = set(m.get("files") or ()) if m and m.get("state") == "finished" and "files" in m else None
    bad = []
    for p in run_files(folder):
        top, _, rest = p.partition("/")
        if listed is not None and p in listed:
            continue
        if rest:
            ok = top in RUN_DIRS and p.endswith(RUN_DIRS[top]) and "/" not in rest
            if listed is not None:
                ok = ok and top == "render"
        else:
            # an atomic writer's temporary copy left by a kill: <name>.tmp<suffix> of a run's file
            base = p.split(".tmp")[0] if ".tmp" in p else None
            ok = p in ADDED_AFTER or (listed is None and (p in RUN_FILE_NAMES or base in RUN_FILE_NAMES))
        if not ok:
            bad.append(p)
    for e in folder.iterdir():  # empty folders, links
        if e.is_symlink():
            bad.append(e.name)
        elif e.is_dir() and e.name not in RUN_DIRS and not any(x.startswith(e.name + "/") for x in bad):
            bad.append(e.name + "/")
    return sorted(set(bad))


def is_finished_staging(folder: Path) -> bool:
    m = read_marker(folder)
    return bool(m and m.get("tool") == "studsim" and m.get("state") == "finished" and (folder / "summary.json").is_file())


def classify(folder: Path, staging: bool = False) -> str:
    """``absent``, ``empty``, ``run`` (a studsim run's folder, finished or not, holding only what
    the run wrote), ``file`` (not a folder), ``link`` (a symbolic link), or ``foreign`` (a folder
    with things studsim did not write, or a folder it cannot prove a run's).  ``staging``: the
    folder is a staging folder, which is a run's only with a marker."""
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
        return "foreign" if _unproved(folder, m) else "run"
    if not staging and (folder / "summary.json").is_file() and (folder / "config.resolved.toml").is_file() \
            and not _unproved(folder, None):
        return "run"  # a run folder of a version before the marker
    return "foreign"


def _describe(folder: Path, n: int = 4) -> str:
    try:
        names = sorted(p.name + ("/" if p.is_dir() else "") for p in folder.iterdir())
    except OSError:
        return "?"
    more = f" and {len(names) - n} more" if len(names) > n else ""
    return ", ".join(names[:n]) + more


def _refuse_foreign(folder: Path, what: str, staging: bool = False):
    kind = classify(folder, staging)
    if kind == "file":
        raise UserError(f"{folder}: is a file, not a folder; choose another {what}")
    if kind == "link":
        raise UserError(f"{folder}: is a symbolic link; give the folder it points to ({os.path.realpath(folder)})")
    if kind == "foreign":
        m = read_marker(folder)
        if m and m.get("tool") == "studsim":
            bad = _unproved(folder, m)
            listing = ", ".join(bad[:4]) + (f" and {len(bad) - 4} more" if len(bad) > 4 else "")
            raise UserError(f"{folder}: a run's folder that also holds files studsim did not write ({listing}); "
                            f"move them out of it, or choose another {what}")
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
    holder's PID and host (for the message a second run gets).  A lock path that is a
    symbolic link, or a file that is not a studsim lock, is the user's: refused, never
    followed, truncated or removed."""

    def __init__(self, out: Path):
        self.path = lock_of(out)
        self.fd = None
        self.ino = None

    def _check_not_users(self):
        if self.path.is_symlink():
            raise UserError(f"{self.path}: is a symbolic link, not a studsim lock; remove it or choose another --out")
        if not os.path.lexists(self.path):
            return
        if not self.path.is_file():
            raise UserError(f"{self.path}: exists and is not a studsim lock file; remove it or choose another --out")
        try:
            text = self.path.read_text()
        except (OSError, UnicodeDecodeError):
            text = None
        if text is not None and text.strip() == "":
            return  # created by a run that was killed before it wrote its name
        try:
            d = json.loads(text) if text is not None else None
        except ValueError:
            d = None
        if not (isinstance(d, dict) and {"pid", "host", "since"} <= set(d)):
            raise UserError(f"{self.path}: exists and is not a studsim lock file; remove it or choose another --out")

    def acquire(self):
        while True:
            self._check_not_users()
            try:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o644)
            except OSError as e:
                if e.errno == errno.ELOOP:
                    raise UserError(f"{self.path}: is a symbolic link, not a studsim lock; remove it or choose "
                                    "another --out") from None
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
            try:  # what was checked above is still what is there (no swap between the check and the open)
                self._check_not_users()
            except UserError:
                os.close(fd)
                raise
            os.ftruncate(fd, 0)
            os.write(fd, json.dumps({"tool": "studsim", "pid": os.getpid(), "host": socket.gethostname(),
                                     "since": time.strftime("%Y-%m-%dT%H:%M:%S%z")}).encode())
            self.fd = fd
            self.ino = os.fstat(fd).st_ino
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
                st = os.lstat(self.path)
                if st.st_ino == self.ino and not self.path.is_symlink():  # still our file
                    self.path.unlink()
            except FileNotFoundError:
                pass
            finally:
                os.close(self.fd)
                self.fd = None


def _run_id(folder: Path) -> str | None:
    m = read_marker(folder)
    return m.get("run_id") if m and m.get("tool") == "studsim" else None


def recover(out: Path) -> str | None:
    """Complete a publish that a kill interrupted (call with the lock held).  Returns what
    was done, or None when there was nothing to do.

    States (S = ``<out>.partial`` marked finished, whose marker names in ``replaces`` the run
    it replaces, O = ``<out>``, D = that run moved aside, :func:`aside_of`): S and O: killed
    before the earlier run was moved aside -> publish; S, no O: killed between the two
    renames -> move S in (and remove D); no S, O and D: killed before D was removed -> remove
    D; no S, D, no O: D is the only copy -> move it back.  D is found by its identity only:
    a user's ``<out>.old`` or any other folder is never touched."""
    staging = staging_of(out)
    if staging.is_dir() and is_finished_staging(staging):
        publish(staging, out)
        return f"{out}: finished the publish of a run that was stopped while publishing"
    prefix = f".{out.name}.studsim-aside-"
    try:
        asides = sorted(p for p in out.parent.iterdir() if p.name.startswith(prefix))
    except OSError:
        asides = []
    done = None
    for d in asides:
        rid = d.name[len(prefix):]
        if not d.is_dir() or d.is_symlink() or _run_id(d) != rid or classify(d) != "run":
            continue  # not provably the run it is named after: left alone
        o = read_marker(out) if os.path.lexists(out) else None
        if o is not None and o.get("replaces") == rid:
            _remove_run(d)
        elif not os.path.lexists(out):
            os.replace(d, out)
            done = f"{out}: restored the earlier run from {d.name}"
    return done


def _remove_run(folder: Path):
    """Remove a run's folder, its marker last: a kill part-way leaves a folder that still
    proves itself a run's, which the next :func:`recover` removes."""
    for e in folder.iterdir():
        if e.name == MARKER:
            continue
        if e.is_dir() and not e.is_symlink():
            shutil.rmtree(e)
        else:
            e.unlink()
    (folder / MARKER).unlink(missing_ok=True)
    folder.rmdir()


def publish(staging: Path, out: Path):
    """Swap the finished staging folder in for ``out`` in recoverable steps (see the module)."""
    if not is_finished_staging(staging):
        earlier = None
        if os.path.lexists(out) and classify(out) == "run":
            # an older version's run folder has no identity: it gets one for its move aside
            earlier = _run_id(out) or "legacy-" + uuid.uuid4().hex
        write_marker(staging, "finished", files=run_files(staging), replaces=earlier)
    crash_point("publish:marked")
    rid = read_marker(staging).get("replaces")
    if os.path.lexists(out):
        kind = _refuse_foreign(out, "--out")
        legacy = rid is not None and rid.startswith("legacy-") and _run_id(out) is None
        if kind == "run" and rid is not None and (_run_id(out) == rid or legacy):
            os.replace(out, aside_of(out, rid))
        elif kind == "empty":
            os.rmdir(out)
        else:
            raise UserError(f"{out}: is not the run this one replaces (another run was published there "
                            "meanwhile?); nothing was moved")
    crash_point("publish:aside")
    os.replace(staging, out)
    crash_point("publish:in")
    if rid is not None:
        d = aside_of(out, rid)
        if os.path.lexists(d) and (classify(d) == "run" or rid.startswith("legacy-")):
            _remove_run(d) if (d / MARKER).is_file() else shutil.rmtree(d)


def check_out(out) -> Path:
    """``out`` as an absolute path, or a one-line refusal: the file system's root, a name
    that is no folder's (``.``, ``..``), or the folder the user is in or one above it (the
    publish would replace the shell's own folder)."""
    p = Path(os.path.abspath(out))
    if p.name in ("", ".", ".."):
        raise UserError(f"--out {out}: not a usable output folder (the root or no name); choose a folder below it")
    try:
        here = Path(os.getcwd()).resolve()
    except OSError:
        here = None
    if here is not None:
        rp = p.resolve()
        if rp == here or rp in here.parents:
            raise UserError(f"--out {out}: is the folder you are in{'' if rp == here else ' or one above it'}; "
                            "a run replaces its output folder whole: choose a new folder for it")
    return p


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
        check_out(out)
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
            _refuse_foreign(staging, "--out", staging=True)
        done = recover(out)
        if done:
            self.log(done)
            kind = classify(out)
        if self.resume:
            if (staging / "checkpoint.npz").is_file() or (staging / "settle_checkpoint.npz").is_file():
                return
            if kind == "run" and (out / "summary.json").is_file():
                self.finished = True
                return
            raise UserError(f"{staging}: no checkpoint to resume from")
        if kind == "run" and (out / "summary.json").is_file() and not self.force:
            raise UserError(f"{out}: holds the outputs of an earlier run; use --force to replace them")
        rid = _run_id(out) if kind == "run" else None
        if rid is not None and os.path.lexists(aside_of(out, rid)):
            # the publish would move the earlier run there: a folder of that name that recover()
            # left alone is not provably an interrupted publish's, so it is neither replaced nor used
            raise UserError(f"{aside_of(out, rid)}: a folder has the name the earlier run at {out} is moved aside to "
                            "while the new one is published; move or remove it, then run again")
        if os.path.lexists(staging):
            shutil.rmtree(staging)
        try:
            staging.mkdir()
        except OSError as e:
            raise UserError(f"{staging}: cannot create the folder ({e.strerror})") from None
        write_marker(staging, "running", None if self.case is None else str(self.case))

    def publish(self):
        publish(self.staging, self.out)

    def __exit__(self, exc_type, exc, tb):
        try:
            if exc_type is not None and self.staging.is_dir() and not any(
                    (self.staging / n).is_file() for n in ("checkpoint.npz", "settle_checkpoint.npz")) \
                    and classify(self.staging, staging=True) == "run":
                # a run that failed before its first checkpoint leaves nothing to resume: its
                # staging folder (provably its own) goes, so the failure leaves no folder behind
                _remove_run(self.staging)
        except OSError:
            pass
        finally:
            self.lock.release()
        return False

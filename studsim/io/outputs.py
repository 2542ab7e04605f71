"""Atomic output writing: every file a run writes is either the old file or the whole new
one, and a failed write (a full or read-only disk) leaves no temporary file behind.  The
output folder's life cycle (staging, lock, publish) is :mod:`studsim.io.rundir`."""
from __future__ import annotations

import json
import os
import subprocess
from contextlib import contextmanager
from pathlib import Path

import numpy as np



@contextmanager
def atomic_path(path: Path, suffix: str = ""):
    """The one atomic writer: yields a temporary path beside ``path`` (ending in ``suffix``
    too, for writers that insist on an extension); when the block ends it is flushed to
    disk and renamed over ``path``, and on an error it is removed, so ``path`` is always
    either the old file or the whole new one."""
    path = Path(path)
    tmp = path.with_name(f"{path.name}.tmp{suffix}")
    try:
        yield tmp
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        if e.filename is None:  # a writer's bare error (a full disk): name the file it was writing
            raise OSError(e.errno, e.strerror or str(e), str(path)) from e
        raise
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write_text(path: Path, text: str):
    with atomic_path(path) as tmp:
        Path(tmp).write_text(text)


def atomic_write_json(path: Path, obj):
    atomic_write_text(path, json.dumps(obj, indent=2, default=_json_default) + "\n")


def _json_default(o):
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o)}")


def atomic_savez(path: Path, **arrays):
    with atomic_path(path, ".npz") as tmp:
        np.savez(tmp, **arrays)


def atomic_savefig(fig, path: Path, dpi: int = 120):
    """Save a matplotlib figure atomically and close it."""
    import matplotlib.pyplot as plt
    with atomic_path(path, Path(path).suffix) as tmp:
        fig.savefig(tmp, dpi=dpi)
    plt.close(fig)


def write_csv(path: Path, columns: dict[str, np.ndarray], fmt="%.9g"):
    """A table of equal-length columns, one header line of the names (units in the names);
    numeric columns in ``fmt``, text columns as they are."""
    names = list(columns)
    cols = [np.asarray(columns[n]) for n in names]
    n = len(cols[0]) if cols else 0
    text = [c.dtype.kind in "US" for c in cols]
    out = [",".join(names)]
    if n:
        parts = [c.astype(str) if t else np.char.mod(fmt, c.astype(float)) for c, t in zip(cols, text)]
        out.extend(",".join(row) for row in zip(*parts))
    with atomic_path(path) as tmp:
        Path(tmp).write_text("\n".join(out) + "\n")


def write_csv_rows(path: Path, columns: dict[str, list]):
    """A table of mixed columns (text, numbers, empty for None) as CSV, atomically."""
    import csv
    import io
    names = list(columns)
    n = len(next(iter(columns.values()))) if columns else 0
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(names)
    for i in range(n):
        w.writerow(["" if columns[c][i] is None else (repr(columns[c][i]) if isinstance(columns[c][i], float)
                                                      else columns[c][i]) for c in names])
    atomic_write_text(path, buf.getvalue())


def head_commit(folder=None) -> str | None:
    """The commit of the checkout holding ``folder`` (default: this package), ``-dirty``
    appended when tracked files differ from it; None outside a git checkout."""
    try:
        here = Path(folder) if folder is not None else Path(__file__).resolve().parent
        r = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=5)
        head = r.stdout.strip()
        if not head:
            return None
        d = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=here, capture_output=True,
                           text=True, timeout=5)
        return head + ("-dirty" if d.returncode == 0 and d.stdout.strip() else "")
    except Exception:
        return None


#: the commit of the code this process imported, read when it imported it: a long-lived process
#: (a sweep's worker) runs the code it loaded, whatever the checkout is committed to later
_COMMIT = head_commit()


def git_commit() -> str | None:
    """The commit of the code this process runs (read at import; ``-dirty``: tracked files
    differed from it then), None outside a git checkout."""
    return _COMMIT


def arrays_digest(arrays: dict) -> str:
    """SHA-256 over the arrays' names, dtypes, shapes and bytes, in name order (the checksum
    of a checkpoint or a cached bed)."""
    import hashlib
    import numpy as np
    h = hashlib.sha256()
    for k in sorted(arrays):
        a = np.ascontiguousarray(arrays[k])
        h.update(f"{k}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes() if a.dtype.kind != "U" else str(a).encode())
    return h.hexdigest()


def read_summary(path) -> dict:
    """A run's summary.json as a dict; one line naming the file when it does not read (a
    truncated or edited file) instead of the JSON parser's bare message."""
    import json
    from ..errors import UserError
    path = Path(path)
    try:
        d = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise UserError(f"{path}: does not read as a run's summary ({type(e).__name__}: {e}); rerun that run "
                        "(--force) or remove its folder") from None
    if not isinstance(d, dict):
        raise UserError(f"{path}: does not read as a run's summary (a JSON {type(d).__name__}, not an object)")
    return d

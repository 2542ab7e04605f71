"""Files the stand-alone commands write (``plot``, ``compare``, ``table``, ``lab``,
``geometry``) into a folder the user names: written only where nothing is, or over a file
studsim can prove it wrote.

The proof is ``.studsim-outputs.json`` in the file's folder: each file studsim wrote there
with the SHA-256 of what it wrote.  A file of that name which is not listed (the user's own
``timeseries.png``, a thesis chapter named ``shapes.csv``), or whose bytes changed since
(the user edited the figure), is refused before anything is written, with one line naming
it; so is a folder where a file goes, and a link.  Writing the same outputs again (``plot``
after a new run) replaces them.
"""
from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

from ..errors import UserError
from .outputs import atomic_write_text

MANIFEST = ".studsim-outputs.json"


def _digest(p: Path) -> str:
    h = hashlib.sha256()
    with open(p, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _manifest(folder: Path) -> dict:
    try:
        d = json.loads((folder / MANIFEST).read_text())
        return d.get("files", {}) if d.get("tool") == "studsim" and isinstance(d.get("files"), dict) else {}
    except (OSError, ValueError, AttributeError):
        return {}


def claim(paths, option: str = "--out"):
    """Refuse (:class:`UserError`) when one of ``paths`` cannot be written without loss: it is
    a folder or a link, its folder is a file, or it exists and is not, byte for byte, a file
    studsim wrote there (module docstring).  Call before any work."""
    for p in map(Path, paths):
        parent = p.parent
        for up in (parent, *parent.parents):
            if os.path.lexists(up) and not up.is_dir():
                raise UserError(f"{option} {p}: {up} is a file, not a folder")
        if p.is_symlink():
            raise UserError(f"{option} {p}: is a link; studsim writes only its own files (choose another {option})")
        if not os.path.lexists(p):
            continue
        if p.is_dir():
            raise UserError(f"{option} {p}: is a folder; this writes a file there (name a file, or another folder)")
        listed = _manifest(parent).get(p.name)
        if listed is None or listed != _digest(p):
            raise UserError(f"{option} {p}: exists and is not a file studsim wrote there"
                            f"{' (it changed since)' if listed else ''}; studsim never replaces it: move it away or "
                            f"choose another {option}")


def record(paths):
    """Note ``paths`` (just written) in their folders' manifests."""
    by_folder: dict[Path, list[Path]] = {}
    for p in map(Path, paths):
        by_folder.setdefault(p.parent, []).append(p)
    for folder, ps in by_folder.items():
        files = _manifest(folder)
        files.update({p.name: _digest(p) for p in ps if p.is_file()})
        atomic_write_text(folder / MANIFEST, json.dumps({"tool": "studsim", "files": files}, indent=1, sort_keys=True)
                          + "\n")

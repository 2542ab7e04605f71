"""What a run will cost, said before it starts: particle-steps from the preflight's figures
and a wall time from the rates this machine's earlier runs measured.

Every finished stud run records its measured rate (particle-steps per second: the bed's
spheres times the run's steps over its wall time, settling included) with its sphere count
and threads in ``$STUDSIM_CACHE/rates.json`` (default ``~/.cache/studsim/rates.json``; safe
to delete).  A prediction takes the recorded runs with the same thread count and interpolates
the rate in log(spheres) between the nearest sizes below and above (the nearest one alone
beyond them), among the runs of the same kind of work (:func:`workload`: a bed of spheres alone,
or with flexible grass, whose fibre sub-steps cost more than its spheres, or coupled to the FEM): small beds run slower per particle (per-step overheads), large ones faster
until memory latency sets in, so the rate depends on the size more than on anything else.
A size is predicted only from runs within a factor 2 of it, or between two recorded sizes at
most a factor 8 apart; otherwise, or with no recorded run on this machine, the wall time is
not guessed and the prediction says so.  The recorded rate is the whole run's (bed building,
and a first run's compilation, included), as the user waits for it.
"""
from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path

#: the most runs the rates file keeps (the newest)
MAX_RECORDS = 200
#: runs shorter than this are not recorded (start-up and compilation would set their rate)
MIN_WALL_S = 5.0


def rates_file() -> Path:
    return Path(os.environ.get("STUDSIM_CACHE", Path.home() / ".cache" / "studsim")) / "rates.json"


def _records() -> list[dict]:
    try:
        d = json.loads(rates_file().read_text())
        return [r for r in d.get("runs", []) if {"spheres", "threads", "particle_steps_per_s"} <= set(r)]
    except (OSError, ValueError, AttributeError):
        return []


#: the kind of work of a bed of spheres alone (also that of a record that names none)
SPHERES = "spheres"


def workload(cfg) -> str:
    """The kind of work a run's rate per particle-step depends on besides its size: the spheres
    alone (with the plain contact law, or the general one of a dashpot or rolling resistance),
    with flexible grass (each DEM step carries the fibres' sub-steps: a grass + infill bed steps
    several times slower per sphere) or with the FEM coupling, by scheme (the assembly's mesh and
    compliance set up, and a solve per exchange for the deformable schemes)."""
    kinds = [SPHERES]
    used = ["infill", "steel"] + (["fibre"] if cfg["grass"]["mode"] != "none" else [])
    if any(cfg["materials"][m]["restitution"] < 1.0 or cfg["materials"][m]["rolling_friction"] > 0.0 for m in used):
        # a dashpot or rolling resistance: the pair phase runs the general law pair by pair, not the
        # vectorised plain one (dem.engine.phase_pairs)
        kinds.append("general contact law")
    if cfg["grass"]["mode"] == "flexible":
        kinds.append("flexible grass")
    if cfg["coupling"]["scheme"] != "none":  # rigid: the assembly's mesh as a wall; explicit, implicit: solves
        kinds.append(f"FEM coupling ({cfg['coupling']['scheme']})")
    return " + ".join(kinds)


def record(spheres: int, threads: int, particle_steps: float, wall_s: float, kind: str = SPHERES) -> None:
    """Add a finished run's measured rate, of a run of ``kind`` (:func:`workload`; a cache: a
    failure to write it is ignored)."""
    if not (spheres > 0 and wall_s >= MIN_WALL_S and particle_steps > 0):
        return  # a run of a few seconds measures its start-up, not its rate
    runs = _records()
    runs.append({"spheres": int(spheres), "threads": int(threads), "particle_steps_per_s": particle_steps / wall_s,
                 "kind": kind, "when": time.strftime("%Y-%m-%dT%H:%M:%S%z")})
    try:
        from .io.outputs import atomic_write_json
        rates_file().parent.mkdir(parents=True, exist_ok=True)
        atomic_write_json(rates_file(), {"runs": runs[-MAX_RECORDS:]})
    except OSError:
        pass


def predict(spheres: float, steps: float, threads: int, kind: str = SPHERES) -> dict:
    """{particle_steps, rate, wall_s, basis}: ``rate`` [particle-steps/s] and ``wall_s`` None
    when no earlier run of ``kind`` (:func:`workload`) with ``threads`` threads is recorded here."""
    ps = float(spheres) * float(steps)
    what = "" if kind == SPHERES else f" of {kind}"
    out = {"particle_steps": ps, "particle_steps_per_s": None, "wall_s": None,
           "basis": f"no earlier run{what} on this machine with this thread count"}
    runs = [r for r in _records() if r["threads"] == threads and r.get("kind", SPHERES) == kind]
    if not runs or not spheres > 0:
        return out
    near = [r for r in runs if 0.5 <= r["spheres"] / spheres <= 2.0]
    spans = any(a["spheres"] < spheres < b["spheres"] and b["spheres"] / a["spheres"] <= 8.0
                for a in runs for b in runs)
    if not near and not spans:
        n = min(runs, key=lambda r: abs(math.log(r["spheres"] / spheres)))["spheres"]
        out["basis"] = (f"no earlier run{what} of a similar size on this machine with {threads} thread(s) "
                        f"(the nearest: {n} spheres)")
        return out
    by_size: dict[int, list[float]] = {}
    for r in runs:
        by_size.setdefault(int(r["spheres"]), []).append(float(r["particle_steps_per_s"]))
    sizes = sorted(by_size)
    med = {n: sorted(v)[len(v) // 2] for n, v in by_size.items()}
    below = [n for n in sizes if n <= spheres]
    above = [n for n in sizes if n >= spheres]
    if below and above and below[-1] != above[0]:
        a, b = below[-1], above[0]
        w = (math.log(spheres) - math.log(a)) / (math.log(b) - math.log(a))
        rate = math.exp((1 - w) * math.log(med[a]) + w * math.log(med[b]))
        basis = f"interpolated between runs of {a} and {b} spheres"
    else:
        n = below[-1] if below else above[0]
        rate = med[n]
        basis = f"the rate of {len(by_size[n])} earlier run(s) of {n} spheres"
    out.update(particle_steps_per_s=rate, wall_s=ps / rate, basis=f"{basis}{what} on {threads} thread(s)")
    return out


def duration(seconds: float) -> str:
    """A wall time for people: seconds under 2 minutes, minutes under 2 hours, else hours."""
    w = seconds
    return f"{w:.0f} s" if w < 120 else f"{w / 60:.1f} min" if w < 7200 else f"{w / 3600:.1f} h"


def describe(p: dict) -> str:
    """One line: the particle-steps and, where known, the wall time."""
    line = f"about {p['particle_steps']:.3g} particle-steps"
    if p["wall_s"] is not None:
        t = duration(p["wall_s"])
        line += f", about {t} here at {p['particle_steps_per_s'] / 1e6:.3g} M particle-steps/s ({p['basis']})"
    else:
        line += f" (wall time not predicted: {p['basis']})"
    return line

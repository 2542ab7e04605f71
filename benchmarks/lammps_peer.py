"""The same settled bed in LAMMPS: the peer half of ``bench_dem.py --vs-lammps``.

What is the same as studsim's scene (``dem.scene.Scene`` with the box and a settled bed):
the spheres' positions, radii, velocities and spins; the linear spring-slider contact with
Yade's stiffnesses (kn = 2 E1 r1 E2 r2 / (E1 r1 + E2 r2), ks the same with E nu; for one
material and one radius kn = E r, ks = nu kn; on a steel facet, whose radius is 2 r in Yade's mixing,
kn ~ 2 E r), the friction
(tan 38 deg sphere-sphere, tan 0.5 rad sphere-steel), no viscous damping, Cundall's
non-viscous damping 0.2 on forces and torques (``fix damping/cundall``), the time step, the
gravity and the Verlet skin in metres.  LAMMPS runs ``pair_style gran/hooke/history`` (the style with an OPENMP variant) and
one ``fix wall/gran/region granular hooke ... tangential linear_history`` on the box as a block
region open at the top (``side in``, ``open 6``: one pass over the atoms for the floor and
the four sides, where three plane fixes made three; the legacy ``wall/gran hooke/history``
of LAMMPS 2025.7 turned every coordinate into NaN within 20 steps with zero damping
coefficients), ``fix nve/sphere`` integration.  ``atom_modify ... sort 0 0.0``: the atoms
stay in the data file's order, studsim's spatial (Morton) order, where LAMMPS's default sort
at the start of every run would reorder them into thin bins (Pair 19-21 -> 14-15 ms a step
on the 100k bed).  As a LAMMPS user tunes it; ``newton on``, ``-sf omp -pk omp 1``, other sort
bins and ``pair_style granular`` were measured no faster, and ``-sf opt`` has no granular
styles in the wheel.

What differs, and is named in docs/performance.md with its cost: studsim's walls are
triangle meshes (every sphere near the box tests its candidate facets) where LAMMPS's are
analytic planes; studsim applies Yade's contact-point torque (r - overlap/2 lever) and
LAMMPS the r lever; studsim reduces each sphere's forces in a separate gather (no scattered
writes), LAMMPS with newton off computes each pair twice across ranks' ghosts but once
within a rank (``newton_pair`` off is what granular history needs with ``comm_modify vel``).

Needs the ``lammps`` wheel (PyPI: ``pip install lammps mpich``: its ``lmp`` executable has
the GRANULAR, OPENMP and OPT packages) or Debian's ``lammps``; ``find_lmp()`` says which.
"""
from __future__ import annotations

import math
import os
import re
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import numpy as np


def lmp_library_path() -> list[str]:
    """The folders the PyPI ``lmp`` needs on LD_LIBRARY_PATH: the ``mpich`` wheel puts
    libmpi.so.12 in the environment's own ``lib/`` (``sys.prefix``: a virtual environment's,
    not the base interpreter's), so that folder comes first, then the interpreter's LIBDIR;
    each once, and only those that exist."""
    out = []
    for d in (os.path.join(sys.prefix, "lib"), sysconfig.get_config_var("LIBDIR"),
              os.path.join(sys.base_prefix, "lib")):
        if d and os.path.isdir(d) and d not in out:
            out.append(d)
    return out


def find_lmp() -> tuple[str, dict] | None:
    """(path of an ``lmp`` executable, environment to run it in) or None.  The PyPI wheel's
    executable needs MPICH's libmpi.so.12 from the ``mpich`` wheel: :func:`lmp_library_path`
    is put on LD_LIBRARY_PATH."""
    env = dict(os.environ)
    libs = ":".join(lmp_library_path())
    env["LD_LIBRARY_PATH"] = libs + (":" + env["LD_LIBRARY_PATH"] if env.get("LD_LIBRARY_PATH") else "")
    try:
        import lammps  # noqa: F401  (the PyPI wheel)
        exe = Path(lammps.__file__).with_name("lmp")
        if exe.exists():
            return str(exe), env
    except Exception:
        pass
    for name in ("lmp", "lmp_serial", "lmp_stable"):
        exe = shutil.which(name)
        if exe:
            return exe, env
    return None


def find_mpiexec() -> str | None:
    """The MPICH ``mpiexec`` that matches the wheel's libmpi (the interpreter's own bin
    folder), else any on the PATH."""
    own = Path(sys.prefix) / "bin" / "mpiexec"
    return str(own) if own.exists() else shutil.which("mpiexec")


def scene_constants(s) -> dict:
    """The contact constants of a one-material bed in a steel box, from the scene's own
    material table (so that they are the ones studsim runs)."""
    from dem.contact_physics import POISSON, WALL_RADIUS_FACTOR, YOUNG, mixed_friction, sphere_sphere_stiffness
    mprop = s.material_table()
    m_s = int(s.mat[0])
    if not np.all(s.mat == m_s):
        raise ValueError("the side-by-side bed has one sphere material")
    r = float(s.radius[0])
    if not np.all(s.radius == r):
        raise ValueError("the side-by-side bed is monodisperse (gran/hooke takes one kn)")
    m_w = int(s.wall_mat[0])
    kn, ks = sphere_sphere_stiffness(mprop[m_s, YOUNG], r, mprop[m_s, POISSON], mprop[m_s, YOUNG], r,
                                     mprop[m_s, POISSON])
    # a facet's radius in Yade's mixing is WALL_RADIUS_FACTOR r (Ig2_Facet_Sphere_ScGeom's refR1)
    knw, ksw = sphere_sphere_stiffness(mprop[m_s, YOUNG], r, mprop[m_s, POISSON], mprop[m_w, YOUNG],
                                       WALL_RADIUS_FACTOR * r, mprop[m_w, POISSON])
    return {"radius_m": r, "kn_N_m": kn, "ks_N_m": ks, "mu": float(mixed_friction(mprop, m_s, m_s)),
            "kn_wall_N_m": knw, "ks_wall_N_m": ksw, "mu_wall": float(mixed_friction(mprop, m_s, m_w)),
            "density_kg_m3": float(s.mass[0] / (4.0 / 3.0 * math.pi * r**3))}


def write_inputs(s, folder: Path, steps: int, warm_steps: int = 200, box_half_m: float | None = None) -> Path:
    """Write ``bed.data`` and ``in.bench`` for scene ``s`` (the bench's settled bed in the
    box) into ``folder``; returns the input file's path.  ``warm_steps`` run first (the
    contacts' shear history builds up, as studsim's loaded bed runs 200 steps), then
    ``steps`` are timed by LAMMPS's own loop timer."""
    from geometry.builders import BOX_INSIDE_M
    c = scene_constants(s)
    L2 = (box_half_m if box_half_m is not None else BOX_INSIDE_M / 2)
    n = s.n_spheres
    ztop = float(s.pos[:, 2].max()) + 4 * c["radius_m"]
    folder.mkdir(parents=True, exist_ok=True)
    ids = np.arange(1, n + 1)
    with open(folder / "bed.data", "w") as f:
        f.write("studsim settled bed\n\n")
        f.write(f"{n} atoms\n1 atom types\n\n")
        f.write(f"{-L2:.9g} {L2:.9g} xlo xhi\n{-L2:.9g} {L2:.9g} ylo yhi\n{0.0:.9g} {ztop:.9g} zlo zhi\n\nAtoms # sphere\n\n")
        np.savetxt(f, np.column_stack([ids, np.ones(n), 2 * s.radius, np.full(n, c["density_kg_m3"]), s.pos]),
                   fmt=["%d", "%d", "%.17g", "%.17g", "%.17g", "%.17g", "%.17g"])
        f.write("\nVelocities\n\n")
        np.savetxt(f, np.column_stack([ids, s.vel, s.angvel]), fmt=["%d"] + ["%.17g"] * 6)
    skin = float(s.skin)
    g = float(np.linalg.norm(s.gravity))
    inp = folder / "in.bench"
    inp.write_text(f"""# studsim's settled bed, for the side-by-side benchmark (benchmarks/lammps_peer.py)
units si
atom_style sphere
atom_modify map array sort 0 0.0
boundary f f f
newton off
comm_modify vel yes
read_data bed.data
pair_style gran/hooke/history {c['kn_N_m']:.17g} {c['ks_N_m']:.17g} 0.0 0.0 {c['mu']:.17g} 0
pair_coeff * *
neighbor {skin:.17g} bin
neigh_modify delay 0 every 1 check yes
fix grav all gravity {g:.17g} vector 0 0 -1
region box block {-L2:.17g} {L2:.17g} {-L2:.17g} {L2:.17g} 0.0 {ztop:.17g} side in open 6
fix walls all wall/gran/region granular hooke {c['kn_wall_N_m']:.17g} 0.0 tangential linear_history {c['ks_wall_N_m']:.17g} 0.0 {c['mu_wall']:.17g} region box
fix damp all damping/cundall {float(s.damping):.17g} {float(s.damping):.17g}
fix int all nve/sphere
timestep {float(s.dt):.17g}
thermo 0
run {warm_steps}
run {steps}
""")
    return inp


_LOOP = re.compile(r"Loop time of ([0-9.eE+-]+) on (\d+) procs for (\d+) steps with (\d+) atoms")
_NEIGH = re.compile(r"Total # of neighbors = (\d+)")
_BUILDS = re.compile(r"Neighbor list builds = (\d+)")
_MEMORY = re.compile(r"Per MPI rank memory allocation \(min/avg/max\) = "
                     r"([0-9.eE+-]+) \| ([0-9.eE+-]+) \| ([0-9.eE+-]+) Mbytes")
_SECTION = re.compile(r"^(Pair|Neigh|Comm|Output|Modify|Other)\s*\|\s*([0-9.eE+-]*)\s*\|\s*([0-9.eE+-]+)", re.M)


def run(inp: Path, mode: str = "serial", threads: int = 1, timeout_s: float = 1800.0) -> dict:
    """Run the input with LAMMPS: ``mode`` "serial" (one process, one thread), "omp"
    (OPENMP package, ``-sf omp -pk omp N``) or "mpi" (N MPICH ranks).  Returns the timed
    run's (the last ``run``'s) loop seconds, steps, atoms, particle-steps/s, neighbour pairs,
    list builds, the memory LAMMPS says each rank allocated (MB, its own estimate) and LAMMPS's
    own split of a step (Pair, Neigh, Comm, Modify = the fixes: walls, damping, integration; ms
    a step, the ranks' average), from LAMMPS's own timer."""
    found = find_lmp()
    if found is None:
        raise RuntimeError("no LAMMPS: pip install lammps mpich (or apt-get install lammps)")
    exe, env = found
    env["OMP_NUM_THREADS"] = str(threads if mode == "omp" else 1)
    cmd = [exe, "-in", inp.name, "-log", "none", "-nocite"]
    if mode == "omp":
        cmd += ["-sf", "omp", "-pk", "omp", str(threads)]
    elif mode == "mpi":
        mpiexec = find_mpiexec()
        if mpiexec is None:
            raise RuntimeError("no mpiexec for the MPI runs")
        cmd = [mpiexec, "-n", str(threads)] + cmd
    elif mode != "serial":
        raise ValueError(f"mode {mode!r}: serial, omp or mpi")
    p = subprocess.run(cmd, cwd=inp.parent, env=env, capture_output=True, text=True, timeout=timeout_s)
    if p.returncode != 0:
        raise RuntimeError(f"LAMMPS ({' '.join(cmd)}) failed:\n{p.stdout[-2000:]}\n{p.stderr[-2000:]}")
    loops = _LOOP.findall(p.stdout)
    if not loops:
        raise RuntimeError(f"no loop timing in LAMMPS's output:\n{p.stdout[-2000:]}")
    t, procs, steps, atoms = loops[-1]
    t, steps, atoms = float(t), int(steps), int(atoms)
    timed = p.stdout[p.stdout.rfind("Loop time of"):]
    sections = {name: float(avg) * 1e3 / steps for name, _, avg in _SECTION.findall(timed)}
    neigh = _NEIGH.findall(p.stdout)
    builds = _BUILDS.findall(p.stdout)
    memory = _MEMORY.findall(p.stdout)
    return {"mode": mode, "threads": threads, "procs": int(procs), "loop_s": t, "steps": steps, "atoms": atoms,
            "particle_steps_per_s": atoms * steps / t, "neighbours": int(neigh[-1]) if neigh else None,
            "list_builds": int(builds[-1]) if builds else None, "section_ms_per_step": sections,
            "memory_MB_per_rank": float(memory[-1][1]) if memory else None}

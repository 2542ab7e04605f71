"""Field exports for ParaView: VTK XML files and one ``.pvd`` collection per kind.

Every ``record.field_interval_s`` of simulated time (0: off) the run writes, under
``<output>/fields/``:

- ``particles_NNNNN.vtp`` (points): ``radius_m``, ``velocity_m_s``, ``angular_velocity_rad_s``,
  ``force_N`` (last step's contact force), ``contacts`` (number of contacts),
  ``displacement_m`` (since the driven motion started);
- ``contacts_NNNNN.vtp`` (optional, ``record.contact_network``): lines between the centres of
  touching spheres, ``normal_force_N`` (kn un - cn un_dot, + in compression),
  ``shear_force_N`` (magnitude);
- ``walls_NNNNN.vtu`` (triangles of the moving walls, at their current pose):
  ``pressure_Pa`` (normal force over area, + pushing into the wall), ``shear_traction_Pa``,
  ``wall_id``; walls that never move (the box) are written once, ``walls_static.vtu``
  (with its own one-frame collection ``walls_static.pvd``);
- ``fem_NNNNN.vtu`` (coupled runs, tetrahedra at the current rigid pose): ``displacement_m``
  (elastic, world frame), cell ``strain``, ``stress_Pa`` (3x3 tensors, world frame),
  ``von_mises_Pa``, ``region``.

Binary (raw appended data), zlib-compressed; particle and wall arrays in single precision
(float32: ParaView needs no more, and it halves the files), FEM arrays in double.  ``particles.pvd``,
``contacts.pvd``, ``walls.pvd``, ``fem.pvd`` list the files with their simulated time
(``timestep``); they are rewritten atomically after each frame, so a killed run leaves a
readable collection of the frames it finished.

- ``fibres_NNNNN.vtp`` (grass runs, polylines): node ``velocity_m_s``, ``displacement_m``,
  segment ``bending_moment_Nm``, ``tuft``.

Frames fall on the asked times (multiples of ``record.field_interval_s`` of motion time, to
within one time step): the run loop ends its chunks there.  The ``.vtp`` files (particles,
contacts, fibres) are VTK PolyData, which meshio does not read (it reads ``.vtu``); read
them with ``pyvista.read`` or VTK, as ParaView does.
"""
from __future__ import annotations

from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

from geometry.mesh import triangle_areas, triangle_normals

from .outputs import atomic_path, atomic_write_text


def _f4(a):
    return np.ascontiguousarray(a, dtype=np.float32)


def _save(mesh, path: Path):
    """VTK XML, raw appended binary data, zlib-compressed (no base64), written to a temporary
    name and moved into place."""
    import vtk
    with atomic_path(path, path.suffix) as tmp:
        w = vtk.vtkXMLPolyDataWriter() if path.suffix == ".vtp" else vtk.vtkXMLUnstructuredGridWriter()
        w.SetInputData(mesh)
        w.SetFileName(str(tmp))
        w.SetDataModeToAppended()
        w.EncodeAppendedDataOff()
        w.SetCompressorTypeToZLib()
        if not w.Write():
            raise OSError(f"{path}: VTK could not write the file")


def write_pvd(path: Path, entries):
    """``entries``: [(time_s, relative file name)]."""
    lines = ['<?xml version="1.0"?>',
             '<VTKFile type="Collection" version="0.1" byte_order="LittleEndian">', "  <Collection>"]
    for t, f in entries:
        lines.append(f'    <DataSet timestep="{t:.9g}" group="" part="0" file={quoteattr(str(f))}/>')
    lines += ["  </Collection>", "</VTKFile>", ""]
    atomic_write_text(path, "\n".join(lines))


def read_pvd(path: Path):
    """[(time_s, absolute path)] of a ``.pvd`` collection."""
    import xml.etree.ElementTree as ET
    root = ET.parse(path).getroot()
    out = []
    for ds in root.iter("DataSet"):
        out.append((float(ds.get("timestep")), Path(path).parent / ds.get("file")))
    return out


class FieldWriter:
    """Writes the frames of one run (see the module docstring)."""

    def __init__(self, folder: Path, interval_s: float, contact_network: bool = False, static_walls=()):
        self.folder = Path(folder)
        self.static_walls = set(static_walls)
        self.interval_s = float(interval_s)
        self.contact_network = bool(contact_network)
        self.entries = {"particles": [], "contacts": [], "walls": [], "fibres": [], "fem": []}
        self.last_t = None
        self.frame = 0
        self.next_t = None
        self.pos0 = None
        self.static_written = False
        self.bytes_written = 0

    @property
    def enabled(self) -> bool:
        return self.interval_s > 0

    def start_motion(self, scene):
        """Reference positions for the particles' displacement (the driven motion starts)."""
        if self.pos0 is None:
            self.pos0 = scene.pos.copy()
            self.next_t = scene.time_s

    def steps_to_next(self, scene, dt: float) -> int | None:
        """Steps until the next frame is due (None: no frame to come), so that the run loop
        can end a chunk on it."""
        if not self.enabled or self.next_t is None:
            return None
        return max(1, int(np.ceil((self.next_t - scene.time_s) / dt - 1e-9)))

    def maybe_write(self, scene, t_run_s: float, driver=None, force: bool = False):
        if not self.enabled or self.next_t is None:
            return False
        if not force and scene.time_s + 1e-12 < self.next_t:
            return False
        self.write(scene, t_run_s, driver)
        self.next_t = scene.time_s + self.interval_s
        return True

    def rewind(self, t_run_s: float, scene_time_s: float):
        """Drop the frames written after ``t_run_s`` (time since the motion started): a
        coupled run went back to scene time ``scene_time_s`` and redoes those steps."""
        if not self.enabled:
            return
        cut = False
        for kind, ents in self.entries.items():
            keep = [(t, n) for t, n in ents if t <= t_run_s + 1e-12]
            if len(keep) == len(ents):
                continue
            for _, name in ents[len(keep):]:
                (self.folder / name).unlink(missing_ok=True)
            self.entries[kind] = keep
            write_pvd(self.folder / f"{kind}.pvd", keep)
            cut = True
        if cut:
            frames = max(self.entries.values(), key=len)
            self.frame = len(frames)
            self.last_t = frames[-1][0] if frames else None
            self.next_t = scene_time_s  # the dropped frame is written again when reached

    def resume(self, scene):
        """Continue the collections a killed run left in its staging folder."""
        import pyvista as pv
        for kind in self.entries:
            p = self.folder / f"{kind}.pvd"
            if p.exists():
                self.entries[kind] = [(t, f.name) for t, f in read_pvd(p)]
        frames = max(self.entries.values(), key=len)
        if not frames:
            return None
        parts = self.entries["particles"]
        if parts:
            first = pv.read(self.folder / parts[0][1])
            self.pos0 = np.asarray(first.points, dtype=float)
        self.frame = len(frames)
        self.next_t = None  # set by the caller from the last frame's time
        self.static_written = (self.folder / "walls_static.vtu").exists()
        self.last_t = frames[-1][0]
        return self.last_t

    # ----------------------------------------------------------------- frames
    def write(self, scene, t_run_s: float, driver=None):
        self.folder.mkdir(parents=True, exist_ok=True)
        k = self.frame
        if scene.n_spheres:
            self._particles(scene, k, t_run_s)
        if scene.fibres is not None:
            self._add("fibres", self._fibre_mesh(scene.fibres), f"fibres_{k:05d}.vtp", t_run_s)
        # walls
        scene.place_wall_vertices()
        moving = [w for w in range(len(scene.wall_names)) if w not in self.static_walls]
        static = [w for w in range(len(scene.wall_names)) if w not in moving]
        tf = scene.triangle_forces()
        if static and not self.static_written:
            m = self._wall_mesh(scene, static, tf, pressures=False)
            _save(m, self.folder / "walls_static.vtu")
            write_pvd(self.folder / "walls_static.pvd", [(0.0, "walls_static.vtu")])  # for ParaView's file list
            self.static_written = True
        if moving:
            m = self._wall_mesh(scene, moving, tf, pressures=True)
            self._add("walls", m, f"walls_{k:05d}.vtu", t_run_s)
        # FEM
        if driver is not None and getattr(driver, "model", None) is not None and driver.rows:
            self._add("fem", self._fem_mesh(scene, driver), f"fem_{k:05d}.vtu", t_run_s)
        for kind, ent in self.entries.items():
            if ent:
                write_pvd(self.folder / f"{kind}.pvd", ent)
        self.frame += 1
        self.last_t = t_run_s

    def _particles(self, scene, k, t_run_s):
        import pyvista as pv
        cloud = pv.PolyData(_f4(scene.pos))
        cloud["radius_m"] = _f4(scene.radius)
        cloud["velocity_m_s"] = _f4(scene.vel)
        cloud["angular_velocity_rad_s"] = _f4(scene.angvel)
        sf = getattr(scene, "sphere_force", None)
        cloud["force_N"] = _f4(sf if sf is not None and len(sf) == scene.n_spheres else np.zeros((scene.n_spheres, 3)))
        cloud["contacts"] = scene.sphere_contact_counts().astype(np.int32)
        cloud["displacement_m"] = _f4(scene.pos - (self.pos0 if self.pos0 is not None else scene.pos))
        self._add("particles", cloud, f"particles_{k:05d}.vtp", t_run_s)
        if self.contact_network:
            i, j, _, fn, fs, _ = scene.pair_forces()
            n = len(i)
            lines = np.column_stack([np.full(n, 2), i, j]).ravel()
            net = pv.PolyData(_f4(scene.pos), lines=lines if n else None)
            net.cell_data["normal_force_N"] = fn
            net.cell_data["shear_force_N"] = np.linalg.norm(fs, axis=1)
            self._add("contacts", net, f"contacts_{k:05d}.vtp", t_run_s)

    @staticmethod
    def _fibre_mesh(f):
        """Tufts as polylines (root to tip; the ghost nodes left out): node velocity and
        displacement, and per segment the bending moment [N m], the mean of its end nodes'
        k_b theta (0 at the tip), and the tuft id."""
        import pyvista as pv
        M = np.zeros(len(f.x))
        e1 = f.x[f.bend[:, 1]] - f.x[f.bend[:, 0]]
        e2 = f.x[f.bend[:, 2]] - f.x[f.bend[:, 1]]
        c = np.einsum("ij,ij->i", e1, e2) / (np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1))
        M[f.bend[:, 1]] = f.bend_kb * np.arccos(np.clip(c, -1.0, 1.0))
        keep = np.ones(len(f.x), bool)
        keep[f.node_start[:-1]] = False  # ghost nodes
        idx = np.cumsum(keep) - 1
        lines = np.column_stack([np.full(f.n_segments, 2), idx[f.seg_a], idx[f.seg_b]]).ravel()
        m = pv.PolyData(_f4(f.x[keep]), lines=lines)
        m.point_data["velocity_m_s"] = _f4(f.v[keep])
        m.point_data["displacement_m"] = _f4((f.x - f.x0)[keep])
        m.cell_data["bending_moment_Nm"] = _f4(0.5 * (M[f.seg_a] + M[f.seg_b]))
        m.cell_data["tuft"] = np.repeat(np.arange(f.n_tufts), np.diff(f.seg_start)).astype(np.int32)
        return m

    def _add(self, kind, mesh, name, t):
        p = self.folder / name
        _save(mesh, p)
        self.bytes_written += p.stat().st_size
        self.entries[kind].append((t, name))

    @staticmethod
    def _wall_mesh(scene, walls, tf, pressures=True):
        import pyvista as pv
        sel = np.isin(scene.twall, walls)
        tri = scene.tris[sel]
        used, inv = np.unique(tri, return_inverse=True)
        pts = scene.xv[used]
        local = inv.reshape(-1, 3)
        faces = np.column_stack([np.full(len(local), 3), local]).ravel()
        m = pv.PolyData(np.ascontiguousarray(pts), faces).cast_to_unstructured_grid()
        m.cell_data["wall_id"] = scene.twall[sel]
        if pressures:
            f = tf[sel]
            nrm = triangle_normals(pts, local)
            area = triangle_areas(pts, local)
            fn = np.einsum("ij,ij->i", f, nrm)
            # wall normals point out of the body: a sphere pushing in gives f . n < 0
            m.cell_data["pressure_Pa"] = -fn / area
            m.cell_data["shear_traction_Pa"] = np.linalg.norm(f - fn[:, None] * nrm, axis=1) / area
        return m

    @staticmethod
    def _fem_mesh(scene, driver):
        import pyvista as pv
        vm = driver.vm
        R = scene.wall_R[driver.wall]
        t = scene.wall_t[driver.wall]
        fl = driver.model.fields(driver.model.solve(driver.last_F))
        pts = vm.points @ R.T + t
        cells = np.column_stack([np.full(len(vm.tets), 4), vm.tets]).ravel()
        g = pv.UnstructuredGrid(cells, np.full(len(vm.tets), pv.CellType.TETRA, dtype=np.uint8),
                                np.ascontiguousarray(pts))
        g.point_data["displacement_m"] = fl["displacement_m"] @ R.T
        rot = lambda a: np.einsum("ab,ebc,dc->ead", R, a, R)  # noqa: E731  R A R^T
        g.cell_data["strain"] = rot(fl["strain"]).reshape(-1, 9)
        g.cell_data["stress_Pa"] = rot(fl["stress_Pa"]).reshape(-1, 9)
        g.cell_data["von_mises_Pa"] = fl["von_mises_Pa"]
        g.point_data["von_mises_nodal_Pa"] = fl["von_mises_nodal_Pa"]
        g.cell_data["region"] = vm.region
        return g

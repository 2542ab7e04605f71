"""Linear-elastic FEM of the deformable assembly (studs + sole plate + foot proxy).

Small strain, quasi-static, in the body frame of the moving foot: the foot proxy's top
surface (``foot_top``) moves with the prescribed rigid motion, so in the body frame its
displacement is zero (homogeneous Dirichlet); loads are nodal forces on the vertices
of the ``contact`` surface, given by the caller (the DEM, through the coupling).

Discretisation: scikit-fem, vector Lagrange tetrahedra P1 or P2 (default P2: the
nearly incompressible foot proxy locks with P1).  The stiffness is assembled and
factorized once (``fem.solvers``); every ``solve`` is one back-substitution.

Loads with P2.  The caller gives forces at the surface *vertices* (the DEM wall's
nodes).  They are read as the P1-consistent load of a piecewise-linear surface traction
``t`` (``M1 t = F``, M1 the P1 surface mass matrix) and that traction is integrated
against the P2 shape functions (``f = M21 t``), so edge nodes get their consistent
share.  Because both spaces reproduce linear fields exactly on flat triangles, the total
force and the total moment about any point are unchanged (to round-off), which
``tests/test_fem.py`` checks.  (Putting vertex forces on P2 vertex dofs alone would be
wrong locally: a P2 vertex shape function integrates to zero over a triangle.)

Sources: linear elasticity forms as ``skfem.models.elasticity``; von Mises
sigma_vm = sqrt(3/2 s:s), s the stress deviator.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from geometry.mesh import VolumeMesh, triangle_areas
from .materials import DEFAULT_MATERIALS, ElasticMaterial
from .solvers import factorize


def region_material_key(name: str) -> str:
    """Material key of a region: ``stud_0`` -> ``stud``; others as named."""
    return name.split("_")[0] if name.startswith("stud_") else name


def _elasticity_form():
    from skfem import BilinearForm
    from skfem.helpers import ddot, sym_grad, trace

    @BilinearForm
    def form(u, v, w):
        eu, ev = sym_grad(u), sym_grad(v)
        return 2.0 * w["mu"] * ddot(eu, ev) + w["lam"] * trace(eu) * trace(ev)

    return form


def _mass_form():
    from skfem import BilinearForm
    from skfem.helpers import dot

    @BilinearForm
    def form(u, v, w):
        return w["rho"] * dot(u, v)

    return form


def _edge_keys(a, b, n):
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    return lo.astype(np.int64) * n + hi.astype(np.int64)


@dataclass
class FemTimings:
    assembly_s: float = 0.0
    factorization_s: float = 0.0
    last_solve_s: float = 0.0
    backend: str = ""


class ElasticModel:
    """Linear elastic model of a ``VolumeMesh`` with regions and boundary groups.

    Parameters
    ----------
    vm : VolumeMesh with ``surfaces['foot_top']`` (driven, fixed in the body frame)
        and ``surfaces['contact']`` (loaded).
    materials : region-key -> ElasticMaterial (keys ``stud``, ``sole``, ``foot``; a
        region named exactly, e.g. ``stud_1``, overrides its family).
    order : 1 or 2 (Lagrange tetrahedra).
    dirichlet : name of the fixed boundary group (default ``foot_top``); ``None`` leaves
        the model free (only for callers that fix dofs themselves).
    backend : linear solver backend (``fem.solvers``).
    """

    def __init__(self, vm: VolumeMesh, materials: dict | None = None, order: int = 2,
                 dirichlet: str | None = "foot_top", load_surface: str = "contact",
                 backend: str = "auto", intorder: int | None = None):
        from skfem import Basis, ElementTetP1, ElementTetP2, ElementVector, MeshTet
        if order not in (1, 2):
            raise ValueError(f"FEM element order must be 1 or 2, got {order}")
        self.vm = vm
        self.order = order
        self.materials = dict(DEFAULT_MATERIALS)
        self.materials.update(materials or {})
        self.mesh = MeshTet(np.ascontiguousarray(vm.points.T, dtype=float),
                            np.ascontiguousarray(vm.tets.T, dtype=np.int64))
        elem = ElementTetP2() if order == 2 else ElementTetP1()
        self.intorder = intorder or 2 * order
        self.basis = Basis(self.mesh, ElementVector(elem), intorder=self.intorder)
        self.ndofs = self.basis.N
        self.timings = FemTimings()
        self._backend = backend
        # per-element Lame parameters
        lam = np.zeros(self.mesh.nelements)
        mu = np.zeros(self.mesh.nelements)
        rho = np.zeros(self.mesh.nelements)
        for rid, name in vm.region_names.items():
            mat = self.material_of(name)
            sel = vm.region == rid
            lam[sel], mu[sel] = mat.lame_Pa
            rho[sel] = mat.density_kg_m3
        if np.any(mu == 0):
            raise ValueError("every tetrahedron needs a region with a material")
        self.lam_e, self.mu_e, self.rho_e = lam, mu, rho
        # fixed dofs
        self.fixed = (self.surface_dofs(vm.surfaces[dirichlet]) if dirichlet
                      else np.zeros(0, dtype=np.int64))
        self.free = np.setdiff1d(np.arange(self.ndofs), self.fixed)
        # load surface and its vertices
        self.load_triangles = np.asarray(vm.surfaces[load_surface], dtype=np.int64)
        self.load_nodes = np.unique(self.load_triangles)
        self.K = None
        self._factor = None

    # ----------------------------------------------------------------- set-up
    def material_of(self, region_name: str) -> ElasticMaterial:
        if region_name in self.materials:
            return self.materials[region_name]
        key = region_material_key(region_name)
        if key not in self.materials:
            raise ValueError(f"no material for region {region_name!r} (give '{key}')")
        return self.materials[key]

    def _qp_field(self, per_element):
        return np.repeat(per_element[:, None], self.basis.X.shape[1], axis=1)

    def assemble(self):
        """Assemble the stiffness [N/m] (once)."""
        from skfem import asm
        t0 = time.perf_counter()
        self.K = asm(_elasticity_form(), self.basis, lam=self._qp_field(self.lam_e),
                     mu=self._qp_field(self.mu_e)).tocsr()
        self.timings.assembly_s = time.perf_counter() - t0
        return self.K

    def factorize(self):
        """Factorize the free-free block once; later solves back-substitute."""
        if self.K is None:
            self.assemble()
        if len(self.fixed) == 0:
            raise ValueError("the model has no fixed dofs: the stiffness is singular")
        t0 = time.perf_counter()
        Kff = self.K[self.free][:, self.free]
        self._factor = factorize(Kff, self._backend)
        self.timings.factorization_s = time.perf_counter() - t0
        self.timings.backend = self._factor.backend
        return self._factor

    @property
    def is_factorized(self) -> bool:
        return self._factor is not None

    def solve_free(self, rhs: np.ndarray) -> np.ndarray:
        """Back-substitution on the free dofs: K_ff^-1 rhs for one right-hand side (nfree,)
        or many (nfree, k); factorizes first when needed."""
        if self._factor is None:
            self.factorize()
        return self._factor.solve(rhs)

    def mass_matrix(self):
        from skfem import asm
        return asm(_mass_form(), self.basis, rho=self._qp_field(self.rho_e)).tocsr()

    def surface_dofs(self, triangles) -> np.ndarray:
        """All dofs (vertex and, for P2, edge) on the given triangles."""
        tri = np.asarray(triangles, dtype=np.int64)
        verts = np.unique(tri)
        dofs = [self.basis.nodal_dofs[:, verts].ravel()]
        if self.order == 2:
            dofs.append(self.basis.edge_dofs[:, self.edge_index(tri)].ravel())
        return np.unique(np.concatenate(dofs))

    def edge_index(self, triangles) -> np.ndarray:
        """skfem edge numbers of the three edges of each triangle, shape (k, 3)."""
        tri = np.asarray(triangles, dtype=np.int64)
        n = self.mesh.nvertices
        ek = _edge_keys(self.mesh.edges[0], self.mesh.edges[1], n)
        order = np.argsort(ek)
        sk = ek[order]
        out = np.empty(tri.shape, dtype=np.int64)
        for j, (a, b) in enumerate([(1, 2), (2, 0), (0, 1)]):  # edge opposite vertex j
            q = _edge_keys(tri[:, a], tri[:, b], n)
            pos = np.searchsorted(sk, q)
            if np.any(pos >= len(sk)) or np.any(sk[np.minimum(pos, len(sk) - 1)] != q):
                raise ValueError("surface triangle edge not found in the volume mesh")
            out[:, j] = order[pos]
        return out

    # ------------------------------------------------------------------ loads
    def _setup_load_map(self):
        """Scalar maps of the P2 load transfer: M1 (factorized) and M21 (module doc)."""
        import scipy.sparse.linalg as sla
        tri = self.load_triangles
        nl = len(self.load_nodes)
        local = np.searchsorted(self.load_nodes, tri)  # (k, 3) local vertex numbers
        A = triangle_areas(self.vm.points, tri)
        # P1 surface mass: A/12 [[2,1,1],[1,2,1],[1,1,2]]
        m1 = np.array([[2, 1, 1], [1, 2, 1], [1, 1, 2]], dtype=float) / 12.0
        r = np.repeat(local, 3, axis=1).ravel()
        c = np.tile(local, (1, 3)).ravel()
        M1 = sp.csc_matrix(((A[:, None, None] * m1[None]).ravel(), (r, c)), shape=(nl, nl))
        # integral of (P2 shape function) x (P1 shape function) over a triangle of area A:
        # vertex i with lambda_j: A/30 (i = j), -A/60 (i != j);
        # edge opposite vertex j with lambda_i: A/15 (i = j), 2A/15 (i != j)
        mv = np.full((3, 3), -1.0 / 60.0)
        np.fill_diagonal(mv, 1.0 / 30.0)
        me = np.full((3, 3), 2.0 / 15.0)
        np.fill_diagonal(me, 1.0 / 15.0)
        ed = self.edge_index(tri)  # (k, 3), edge j opposite vertex j
        # P2 vector dofs of component 0 for the 6 nodes of each triangle
        dof0 = np.hstack([self.basis.nodal_dofs[0, tri], self.basis.edge_dofs[0, ed]])  # (k, 6)
        blocks = A[:, None, None] * np.vstack([mv, me])[None]  # (k, 6, 3)
        rr = np.repeat(dof0, 3, axis=1).ravel()
        cc = np.tile(local, (1, 6)).ravel()
        self._M21_rows = rr
        self._M21_cols = cc
        self._M21_vals = blocks.ravel()
        M21 = sp.csr_matrix((self._M21_vals, (rr, cc)), shape=(self.ndofs, nl))
        self._M21 = M21
        self._M1_lu = sla.splu(M1)

    def load_vector(self, vertex_forces_N: np.ndarray) -> np.ndarray:
        """Global load vector [N] from forces (n_load_nodes, 3) on ``load_nodes``.

        Also accepts (n_load_nodes, 3, k) for k load cases at once (returns (ndofs, k)).
        """
        F = np.asarray(vertex_forces_N, dtype=float)
        nl = len(self.load_nodes)
        if F.shape[:2] != (nl, 3):
            raise ValueError(f"vertex forces must have shape ({nl}, 3), got {F.shape}")
        f = np.zeros((self.ndofs,) + F.shape[2:])
        if self.order == 1:
            f[self.basis.nodal_dofs[:, self.load_nodes].T] = F
            return f
        if not hasattr(self, "_M1_lu"):
            self._setup_load_map()
        for c in range(3):
            t = self._M1_lu.solve(np.ascontiguousarray(F[:, c]))  # nodal traction [N/m2]
            # M21 rows are component-0 dofs; component c dofs are those + c
            contrib = self._M21 @ t
            f[c:] += contrib[: self.ndofs - c]
        return f

    # ------------------------------------------------------------------ solve
    def solve(self, vertex_forces_N: np.ndarray | None = None, load_vector: np.ndarray | None = None):
        """Displacement [m] (ndofs,) for vertex forces (or a ready load vector)."""
        if self._factor is None:
            self.factorize()
        f = self.load_vector(vertex_forces_N) if load_vector is None else np.asarray(load_vector, float)
        t0 = time.perf_counter()
        u = np.zeros(self.ndofs)
        u[self.free] = self._factor.solve(f[self.free])
        self.timings.last_solve_s = time.perf_counter() - t0
        return u

    def solve_dirichlet(self, fixed_values: np.ndarray, load_vector: np.ndarray | None = None):
        """Solve with prescribed values on the fixed dofs (for verification tests)."""
        if self.K is None:
            self.assemble()
        if self._factor is None:
            self.factorize()
        f = np.zeros(self.ndofs) if load_vector is None else np.asarray(load_vector, float).copy()
        u = np.zeros(self.ndofs)
        u[self.fixed] = fixed_values
        rhs = f[self.free] - self.K[self.free][:, self.fixed] @ u[self.fixed]
        u[self.free] = self._factor.solve(rhs)
        return u

    def vertex_displacement(self, u: np.ndarray, nodes: np.ndarray | None = None) -> np.ndarray:
        """Displacement (n, 3) [m] at mesh vertices (default: the load nodes)."""
        nodes = self.load_nodes if nodes is None else np.asarray(nodes)
        return u[self.basis.nodal_dofs[:, nodes]].T

    # ---------------------------------------------------------------- results
    def reaction(self, u: np.ndarray, load_vector: np.ndarray | None = None,
                 point_m=None) -> tuple[np.ndarray, np.ndarray]:
        """Reaction force [N] and moment [N m] that the fixed surface exerts on the body.

        ``point_m``: moment reference (default: centroid of the fixed surface's nodes).
        For a loaded body in equilibrium, reaction + applied load = 0 (force and moment).
        """
        if self.K is None:
            self.assemble()
        f = np.zeros(self.ndofs) if load_vector is None else load_vector
        r = (self.K @ u - f)[self.fixed]  # K u = f + r: r is what the support adds
        x = self.basis.doflocs[:, self.fixed].T
        comp = self.fixed % 3 if self.order == 1 else self.dof_component(self.fixed)
        R = np.zeros(3)
        np.add.at(R, comp, r)
        p0 = self.fixed_centroid() if point_m is None else np.asarray(point_m, float)
        fr = np.zeros((len(r), 3))
        fr[np.arange(len(r)), comp] = r
        M = np.cross(x - p0, fr).sum(axis=0)
        return R, M

    def dof_component(self, dofs):
        """The displacement component (0 x, 1 y, 2 z) of each of ``dofs``."""
        comp = np.empty(self.ndofs, dtype=np.int64)
        for c in range(3):
            comp[self.basis.nodal_dofs[c]] = c
            if self.order == 2:
                comp[self.basis.edge_dofs[c]] = c
        return comp[dofs]

    def fixed_centroid(self) -> np.ndarray:
        return self.basis.doflocs[:, self.fixed].mean(axis=1)

    def applied_resultant(self, vertex_forces_N, point_m=None):
        """Total force [N] and moment [N m] of vertex forces about ``point_m``."""
        F = np.asarray(vertex_forces_N, float)
        x = self.vm.points[self.load_nodes]
        p0 = self.fixed_centroid() if point_m is None else np.asarray(point_m, float)
        return F.sum(axis=0), np.cross(x - p0, F).sum(axis=0)

    def strain_stress(self, u: np.ndarray):
        """Strain [-] and stress [Pa] at quadrature points: arrays (3, 3, nelem, nqp)."""
        g = self.basis.interpolate(u).grad
        eps = 0.5 * (g + np.transpose(g, (1, 0, 2, 3)))
        tr = np.einsum("iiek->ek", eps)
        lam = self.lam_e[:, None]
        mu = self.mu_e[:, None]
        sig = 2.0 * mu[None, None] * eps
        for i in range(3):
            sig[i, i] += lam * tr
        return eps, sig

    @staticmethod
    def von_mises(sig: np.ndarray) -> np.ndarray:
        tr = np.einsum("ii...->...", sig)
        s = sig.copy()
        for i in range(3):
            s[i, i] -= tr / 3.0
        return np.sqrt(1.5 * np.einsum("ij...,ij...->...", s, s))

    def fields(self, u: np.ndarray) -> dict:
        """Derived fields of a solution.

        Returns ``displacement_m`` (nvertices, 3), cell means ``strain`` and
        ``stress_Pa`` (nelem, 3, 3) and ``von_mises_Pa`` (nelem,), nodal
        ``von_mises_nodal_Pa`` (volume-weighted average per region, then the maximum
        over the regions meeting at a node: (nvertices,)), ``peak_von_mises_Pa``
        per region (max over quadrature points), ``tip_deflection_m`` (3, 3) per stud.
        """
        eps, sig = self.strain_stress(u)
        W = self.basis.dx  # (nelem, nqp) quadrature weights x |J|
        vol = W.sum(axis=1)
        mean = lambda a: np.einsum("ijek,ek->eij", a, W) / vol[:, None, None]
        vm_qp = self.von_mises(sig)
        vm_cell = (vm_qp * W).sum(axis=1) / vol
        peak = {}
        nodal = np.zeros(self.mesh.nvertices)
        for rid, name in self.vm.region_names.items():
            sel = self.vm.region == rid
            if not np.any(sel):
                continue
            peak[name] = float(vm_qp[sel].max())
            acc = np.zeros(self.mesh.nvertices)
            wsum = np.zeros(self.mesh.nvertices)
            t = self.vm.tets[sel]
            for j in range(4):
                np.add.at(acc, t[:, j], vm_cell[sel] * vol[sel])
                np.add.at(wsum, t[:, j], vol[sel])
            has = wsum > 0
            nodal[has] = np.maximum(nodal[has], acc[has] / wsum[has])
        return {
            "displacement_m": self.vertex_displacement(u, np.arange(self.mesh.nvertices)),
            "strain": mean(eps),
            "stress_Pa": mean(sig),
            "von_mises_Pa": vm_cell,
            "von_mises_nodal_Pa": nodal,
            "peak_von_mises_Pa": peak,
            "tip_deflection_m": self.tip_deflection(u),
        }

    def tip_nodes(self, k: int, tol_m: float = 1e-6) -> np.ndarray:
        """Vertices of stud k's tip face (lowest plane of the stud region)."""
        rid = [r for r, n in self.vm.region_names.items() if n == f"stud_{k}"]
        if not rid:
            raise ValueError(f"the mesh has no region stud_{k}")
        nodes = np.unique(self.vm.tets[self.vm.region == rid[0]])
        z = self.vm.points[nodes, 2]
        return nodes[z < z.min() + tol_m]

    def tip_deflection(self, u: np.ndarray) -> np.ndarray:
        """Mean displacement (3 studs, 3) [m] of each stud's tip-face vertices."""
        n = sum(1 for v in self.vm.region_names.values() if v.startswith("stud_"))
        return np.array([self.vertex_displacement(u, self.tip_nodes(k)).mean(axis=0) for k in range(n)])

    def natural_frequencies(self, count: int = 6) -> np.ndarray:
        """Lowest ``count`` natural frequencies [Hz] with the fixed surface clamped."""
        import scipy.sparse.linalg as sla
        if self._factor is None:
            self.factorize()
        M = self.mass_matrix()[self.free][:, self.free]
        Kff = self.K[self.free][:, self.free]
        n = len(self.free)
        op = sla.LinearOperator((n, n), matvec=lambda x: self._factor.solve(x), dtype=float)
        w2 = sla.eigsh(Kff, k=count, M=M, sigma=0.0, which="LM", OPinv=op,
                       return_eigenvectors=False)
        return np.sort(np.sqrt(np.abs(w2))) / (2.0 * np.pi)

    def summary(self) -> dict:
        return {"order": self.order, "unknowns": int(len(self.free)), "dofs": int(self.ndofs),
                "tetrahedra": int(self.mesh.nelements), "vertices": int(self.mesh.nvertices),
                "load_nodes": int(len(self.load_nodes)), "backend": self.timings.backend,
                "assembly_s": self.timings.assembly_s,
                "factorization_s": self.timings.factorization_s}

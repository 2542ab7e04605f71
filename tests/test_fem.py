"""FEM verification: patch test, cantilever vs Timoshenko, MMS convergence rates,
equilibrium of reactions, load transfer conservation, symmetry, natural frequency."""
import numpy as np
import pytest

from fem.materials import ElasticMaterial, lame_parameters
from fem.model import ElasticModel
from fem.verification import box_volume_mesh, timoshenko_tip_deflection, uniform_traction_forces

from .conftest import needs_gmsh


def _block(E=1.0, nu=0.3):
    return {"block": ElasticMaterial(E, nu, 1000.0, "block")}


@pytest.mark.parametrize("order", [1, 2])
def test_patch_test_linear_field_reproduced(order):
    vm = box_volume_mesh((1.0, 0.7, 0.5), (3, 3, 2), jitter=0.25, seed=3)
    model = ElasticModel(vm, _block(), order=order, dirichlet="boundary", load_surface="boundary",
                         backend="superlu")
    A = np.array([[1e-3, 2e-3, -1e-3], [0.5e-3, -2e-3, 1e-3], [3e-3, 1e-3, 1.5e-3]])
    b = np.array([1e-4, -2e-4, 3e-4])
    x = model.basis.doflocs  # (3, ndofs)
    comp = model.dof_component(np.arange(model.ndofs))
    exact = (A @ x + b[:, None])[comp, np.arange(model.ndofs)]
    u = model.solve_dirichlet(exact[model.fixed])
    assert len(model.free) > 0
    err = np.abs(u[model.free] - exact[model.free]).max()
    assert err < 1e-12 * np.abs(exact).max() * 1e3  # round-off


def _cantilever(order, nu, cells=(20, 2, 2), L=0.1, b=0.01, h=0.01, E=1e9, P=10.0):
    vm = box_volume_mesh((L, b, h), cells)
    model = ElasticModel(vm, _block(E, nu), order=order, dirichlet="x0", load_surface="x1")
    F = uniform_traction_forces(vm.points, vm.surfaces["x1"], model.load_nodes, (0, 0, -P))
    u = model.solve(F)
    uz = model.vertex_displacement(u)[:, 2].mean()
    return -uz, timoshenko_tip_deflection(P, L, b, h, E, nu), model, u, F


def test_cantilever_p2_matches_timoshenko_within_2_percent():
    d, ref, *_ = _cantilever(2, 0.3)
    assert abs(d / ref - 1) < 0.02, (d, ref)


def test_p1_locks_where_p2_does_not():
    """Nearly incompressible (nu = 0.49): P1 on the same mesh is ten times too stiff
    (0.10 of beam theory), P2 within 5 % (0.95; 0.97 on a mesh twice as fine: the rest is
    the fully clamped end, which beam theory does not have)."""
    d1, ref, *_ = _cantilever(1, 0.49)
    d2, _, *_ = _cantilever(2, 0.49)
    assert d1 < 0.3 * ref
    assert abs(d2 / ref - 1) < 0.05


def test_reaction_balances_load_on_cantilever():
    _, _, model, u, F = _cantilever(2, 0.3)
    R, M = model.reaction(u, model.load_vector(F))
    Fa, Ma = model.applied_resultant(F)
    assert np.abs(R + Fa).max() < 1e-9 * np.abs(Fa).max()
    assert np.abs(M + Ma).max() < 1e-9 * np.abs(Ma).max()


def _mms(order, n):
    """u = a sin(pi x) sin(pi y) sin(pi z) on the unit cube, u = 0 on the boundary."""
    from skfem import Functional, LinearForm, asm
    lam, mu = lame_parameters(1.0, 0.3)
    a = np.array([1.0, 2.0, -1.0])
    vm = box_volume_mesh((1, 1, 1), (n, n, n))
    model = ElasticModel(vm, _block(1.0, 0.3), order=order, dirichlet="boundary", load_surface="boundary",
                         backend="superlu")
    pi = np.pi

    def body(x):
        s = np.sin(pi * x)
        c = np.cos(pi * x)
        g = s[0] * s[1] * s[2]
        H = np.empty((3, 3) + g.shape)
        for i in range(3):
            for j in range(3):
                if i == j:
                    H[i, j] = -pi ** 2 * g
                else:
                    k = 3 - i - j
                    H[i, j] = pi ** 2 * c[i] * c[j] * s[k]
        Ha = np.einsum("ij...,j->i...", H, a)
        return 3 * pi ** 2 * mu * g * a[:, None, None] - (lam + mu) * Ha

    @LinearForm
    def load(v, w):
        return np.einsum("i...,i...->...", body(w.x), v)

    f = asm(load, model.basis)
    u = model.solve(load_vector=f)

    @Functional
    def l2(w):
        g = np.sin(pi * w.x[0]) * np.sin(pi * w.x[1]) * np.sin(pi * w.x[2])
        e = w["uh"] - a[:, None, None] * g
        return np.einsum("i...,i...->...", e, e)

    err = np.sqrt(l2.assemble(model.basis, uh=model.basis.interpolate(u)))
    return 1.0 / n, err


@pytest.mark.parametrize("order,cells,rate", [(1, (4, 8, 16), 2.0), (2, (2, 4, 8), 3.0)])
def test_mms_l2_convergence_rate(order, cells, rate):
    h, e = zip(*[_mms(order, n) for n in cells])
    slope = np.polyfit(np.log(h), np.log(e), 1)[0]
    assert abs(slope - rate) < 0.25, (slope, e)


@pytest.mark.parametrize("order", [1, 2])
def test_assembly_equilibrium_and_load_transfer(assembly_fixture, order):
    model = ElasticModel(assembly_fixture, order=order)
    rng = np.random.default_rng(1)
    F = rng.normal(size=(len(model.load_nodes), 3))
    f = model.load_vector(F)
    Fa, Ma = model.applied_resultant(F)
    # the load vector carries the vertex forces' resultant force and moment unchanged
    comp = model.dof_component(np.arange(model.ndofs))
    fv = np.zeros((model.ndofs, 3))
    fv[np.arange(model.ndofs), comp] = f
    x = model.basis.doflocs.T - model.fixed_centroid()
    assert np.abs(fv.sum(0) - Fa).max() < 1e-12 * np.abs(Fa).max()
    assert np.abs(np.cross(x, fv).sum(0) - Ma).max() < 1e-12 * np.abs(Ma).max()
    u = model.solve(F)
    R, M = model.reaction(u, f)
    assert np.abs(R + Fa).max() < 1e-9 * np.abs(Fa).max()
    assert np.abs(M + Ma).max() < 1e-9 * np.abs(Ma).max()


def test_symmetric_load_gives_symmetric_response(assembly_fixture):
    """The assembly is symmetric about x = 0 (stud_0 on +y, studs 1 and 2 mirrored).
    A vertical load on stud_0's tip: stud 1 and 2 tips move as mirror images and stud 0
    has no x motion, to the mesh's asymmetry (the gmsh mesh itself is not mirrored)."""
    model = ElasticModel(assembly_fixture, order=2)
    tip = model.tip_nodes(0)
    F = np.zeros((len(model.load_nodes), 3))
    F[np.searchsorted(model.load_nodes, tip), 2] = 20.0 / len(tip)
    u = model.solve(F)
    d = model.tip_deflection(u)
    scale = np.abs(d).max()
    mirror = d[2] * np.array([-1, 1, 1])
    assert np.abs(d[1] - mirror).max() < 0.03 * scale
    assert abs(d[0, 0]) < 0.01 * scale
    R, M = model.reaction(u, model.load_vector(F))
    assert abs(R[0]) < 1e-9 * abs(R[2]) and abs(R[2] + 20.0) < 1e-9 * 20.0


def test_first_bending_frequency_of_cantilever():
    """Euler-Bernoulli f1 = (1.8751^2 / 2 pi) sqrt(E I / (rho A L^4)); slender prism L/h = 20."""
    L, b, h, E, rho = 0.2, 0.01, 0.01, 1e9, 1000.0
    vm = box_volume_mesh((L, b, h), (20, 2, 2))
    model = ElasticModel(vm, {"block": ElasticMaterial(E, 0.3, rho)}, order=2, dirichlet="x0",
                         load_surface="x1")
    f = model.natural_frequencies(2)
    I, A = b * h ** 3 / 12, b * h
    f1 = 1.875104 ** 2 / (2 * np.pi) * np.sqrt(E * I / (rho * A * L ** 4))
    # two equal bending modes (square section); shear and rotary inertia lower f by ~0.5 %
    assert abs(f[0] / f1 - 1) < 0.02 and abs(f[1] / f1 - 1) < 0.02, (f, f1)


@needs_gmsh
def test_stud_tip_deflection_converges_under_refinement():
    """Uniform 10 N lateral traction on stud 0's tip face, tip mesh 6 -> 3.5 -> 2 mm:
    monotone, and the last refinement changes the deflection by under 1 %."""
    from fem.verification import tip_convergence
    rows = tip_convergence(tip_mesh_sizes_m=(6e-3, 3.5e-3, 2e-3), mesh_size_m=10e-3, curvature_points=10)
    d = np.array([r["tip_deflection_x_mm"] for r in rows])
    assert np.all(d > 0)
    steps = np.diff(d)
    assert np.all(steps < 0) or np.all(steps > 0), d
    assert abs(steps[-1]) < 0.01 * d[-1], d

"""Contact: signed-distance grids, pressure-overclosure laws, sphere on plane, action = reaction."""
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from test_solver_models import icosphere, slab  # noqa: E402

from kneeprep.errors import SolverError  # noqa: E402
from kneeprep.model.model import Amplitude, ContactPair, Load, Model, RigidBody, Step  # noqa: E402
from kneeprep.solver.contact import law_eval  # noqa: E402
from kneeprep.solver.integrate import compute_forces  # noqa: E402
from kneeprep.solver.params import SolverParams  # noqa: E402
from kneeprep.solver.run import run_model  # noqa: E402
from kneeprep.solver.sdf import build_sdf, sdf_query_many  # noqa: E402
from kneeprep.solver.state import compile_model, vertex_areas  # noqa: E402

R = 20.0
K = 5.0   # MPa/mm


@pytest.fixture(scope="module")
def sphere():
    return icosphere(R, subdiv=6)


@pytest.fixture(scope="module")
def plane():
    return slab(120.0, 120.0, 10.0, top=0.0)


def test_sdf_of_sphere_matches_analytic_distance_and_normal():
    s = icosphere(15.0, subdiv=5)
    g = build_sdf(s.vertices, s.faces, spacing=0.5, band=3.0)
    rng = np.random.default_rng(1)
    pts = rng.uniform(-19, 19, (20000, 3))
    out = np.empty((len(pts), 4))
    sdf_query_many(g.data, g.origin, g.spacing, pts, out)
    r = np.linalg.norm(pts, axis=1)
    near = np.abs(r - 15.0) < 2.0
    # faceting of the polyhedron (sagitta ~ 0.01 mm) + trilinear error
    assert np.abs(out[near, 0] - (r[near] - 15.0)).max() < 0.03
    cosang = (out[near, 1:] * (pts[near] / r[near, None])).sum(1)
    assert cosang.min() > 0.99
    # far inside the band the sign is still right (flood fill)
    assert (out[r < 10.0, 0] < 0).all()
    assert (out[(r > 19.0) & np.isfinite(out[:, 0]), 0] > 0).all()


def test_pressure_laws():
    lp = np.array([K, 0, 0, 0.0])
    assert law_eval(0, lp, np.zeros((0, 2)), 0.2)[0] == pytest.approx(K * 0.2)
    assert law_eval(0, lp, np.zeros((0, 2)), -0.1)[0] == 0.0
    # exponential (Abaqus form): p(0) = p0, p(-c0) = 0, energy is the integral of p
    lp = np.array([2.0, 0.1, 0, 0])
    assert law_eval(1, lp, np.zeros((0, 2)), 0.0)[0] == pytest.approx(2.0)
    assert law_eval(1, lp, np.zeros((0, 2)), -0.1)[0] == pytest.approx(0.0, abs=1e-12)
    hs = np.linspace(-0.1, 0.3, 4001)
    ps = np.array([law_eval(1, lp, np.zeros((0, 2)), h)[0] for h in hs])
    U = law_eval(1, lp, np.zeros((0, 2)), 0.3)[2]
    assert U == pytest.approx(np.trapezoid(ps, hs), rel=1e-6)
    dp = law_eval(1, lp, np.zeros((0, 2)), 0.05)[1]
    assert dp == pytest.approx((law_eval(1, lp, np.zeros((0, 2)), 0.05 + 1e-7)[0]
                                - law_eval(1, lp, np.zeros((0, 2)), 0.05 - 1e-7)[0]) / 2e-7, rel=1e-5)
    # tabular: interpolation, extrapolation, zero below the first point
    tab = np.array([[0.0, 0.0], [0.1, 1.0], [0.3, 5.0]])
    assert law_eval(2, lp, tab, 0.05)[0] == pytest.approx(0.5)
    assert law_eval(2, lp, tab, 0.2)[0] == pytest.approx(3.0)
    assert law_eval(2, lp, tab, 0.4)[0] == pytest.approx(7.0)
    assert law_eval(2, lp, tab, -0.01)[0] == 0.0
    assert law_eval(2, lp, tab, 0.2)[2] == pytest.approx(0.05 + 0.2)


def _pair_model(sphere, plane, delta, law="linear", params=None, table=None, friction=0.0):
    sph = RigidBody("sphere", 1e-3, np.array([0.0, 0.0, R - delta]), np.eye(3) * 0.16,
                    surfaces={"s": type(sphere)(sphere.vertices + [0.0, 0.0, R - delta], sphere.faces)})
    pl = RigidBody("plane", 0.0, np.zeros(3), np.zeros((3, 3)), surfaces={"top": plane}, fixed=True)
    cp = ContactPair("c", master=("plane", "top"), slave=("sphere", "s"), law=law,
                     params=params or {"stiffness": K}, table=table, friction=friction)
    return Model("sp", bodies=[pl, sph], contacts=[cp], steps=[Step("s", 0.01)])


def test_sphere_on_plane_force_overclosure_curve(sphere, plane):
    """Linear law p = k h integrated over the spherical cap (vertex area weights
    = area of the cap surface): F = pi k R delta^2 exactly; the projected-area
    integral would be pi k delta^2 (R - delta / 3)."""
    cache = {}
    area, _ = vertex_areas(sphere.vertices, sphere.faces)
    # icosphere area deficit vs the true sphere (inscribed polyhedron)
    a_fac = area.sum() / (4 * np.pi * R * R)
    for delta in (0.2, 0.5, 1.0, 2.0):
        comp = compile_model(_pair_model(sphere, plane, delta), SolverParams(sdf_spacing=0.5), sdf_cache=cache)
        st = comp.state
        compute_forces(0.0, 0.0, 0.0, comp.bodies, st, comp.springs, comp.contacts, comp.loads, comp.nodes,
                       comp.gravity, 1.0)
        out = comp.contacts.out[0]
        Fz = out[2]
        expected = np.pi * K * R * delta ** 2 * a_fac
        assert Fz == pytest.approx(expected, rel=0.02), delta
        assert abs(out[0]) < 1e-6 * Fz and abs(out[1]) < 1e-6 * Fz
        # centre of pressure on the axis, at the plane (within the overclosure)
        cop = out[5:8] / out[4]
        assert np.abs(cop[:2]).max() < 0.02 and -delta <= cop[2] <= 0.0
        # contact area = cap surface area 2 pi R delta
        assert out[3] == pytest.approx(2 * np.pi * R * delta * a_fac, rel=0.05)
        # action = reaction: the plane (body 0) is fixed, its force is -F
        np.testing.assert_allclose(st.F[1], out[:3], rtol=1e-12)
        np.testing.assert_allclose(st.F[0], -out[:3], rtol=1e-12)
        # stored energy = integral of F d(delta) = pi k R delta^3 / 3
        assert st.E[4] == pytest.approx(np.pi * K * R * delta ** 3 / 3 * a_fac, rel=0.03)


def test_sphere_settles_under_load_at_closed_form_overclosure(sphere, plane):
    F = 50.0
    delta_eq = np.sqrt(F / (np.pi * K * R))
    model = _pair_model(sphere, plane, 0.0)
    model.loads = [Load("press", "force", "sphere", vector=np.array([0.0, 0.0, -1.0]),
                        point=np.array([0.0, 0.0, R]), magnitude=F, amplitude="ramp")]
    model.amplitudes = [Amplitude("ramp", np.array([0.0, 0.02]), np.array([0.0, 1.0]))]
    model.steps = [Step("press", 0.06, damping=400.0, output_interval=0.005)]
    res = run_model(model, progress=False)
    a_fac = vertex_areas(sphere.vertices, sphere.faces)[0].sum() / (4 * np.pi * R * R)
    dz = -res.body_poses[-1, 1, 2, 3]
    assert dz == pytest.approx(delta_eq / np.sqrt(a_fac), rel=0.02)
    assert res.contact_force[-1, 0, 2] == pytest.approx(F, rel=1e-3)
    assert res.contact_area[-1, 0] > 0
    assert not res.message   # the pair touched: no warning


def test_action_reaction_two_free_bodies_with_friction(sphere, plane):
    """Both bodies free, off-centre contact with sliding: forces and moments
    about any point sum to zero."""
    model = _pair_model(sphere, plane, 0.6, friction=0.3)
    pl = model.bodies[0]
    pl.fixed = False
    pl.mass = 5e-3
    pl.inertia = np.diag([3.0, 3.0, 5.0])
    pl.com = np.array([7.0, -4.0, -5.0])
    comp = compile_model(model)
    st = comp.state
    st.v[1] = [30.0, -10.0, -2.0]      # sphere slides and sinks
    st.pi[1] = comp.bodies.Ip[1] * (comp.bodies.Q[1].T @ np.array([0.5, 1.0, -0.3]))
    st.v[0] = [-1.0, 2.0, 0.0]
    compute_forces(0.0, 1e-5, 0.0, comp.bodies, st, comp.springs, comp.contacts, comp.loads, comp.nodes,
                   comp.gravity, 1.0)
    Ft = st.F[0] + st.F[1]
    assert np.abs(Ft).max() < 1e-10 * np.abs(st.F[1]).max()
    M = st.T[0] + np.cross(st.c[0], st.F[0]) + st.T[1] + np.cross(st.c[1], st.F[1])
    assert np.abs(M).max() < 1e-9 * np.abs(st.F[1]).max() * 50
    # friction opposes sliding: tangential force against the relative velocity
    out = comp.contacts.out[0]
    ft = out[:2]
    vrel = st.v[1, :2] - st.v[0, :2]
    assert ft @ vrel < 0
    # regularised Coulomb: |f_t| <= mu * N
    assert np.linalg.norm(ft) <= 0.3 * out[2] * (1 + 1e-9)
    assert st.E[2] > 0    # friction dissipation booked


def test_exponential_and_tabular_pairs_run(sphere, plane):
    for law, prm, tab in (("exponential", {"p0": 0.5, "c0": 0.2}, None),
                          ("tabular", {}, np.array([[0.0, 0.0], [0.2, 1.0], [1.0, 20.0]]))):
        comp = compile_model(_pair_model(sphere, plane, 0.4, law=law, params=prm, table=tab))
        compute_forces(0.0, 0.0, 0.0, comp.bodies, comp.state, comp.springs, comp.contacts, comp.loads,
                       comp.nodes, comp.gravity, 1.0)
        Fz = comp.contacts.out[0, 2]
        # independent quadrature of the law over the cap (cap-surface measure):
        # F = int p(h) 2 pi R dz with h = delta - z, z = height above the lowest point
        z = np.linspace(0, 0.4 + (0.2 if law == "exponential" else 0.0), 20001)
        h = 0.4 - z
        p = np.array([law_eval(1 if law == "exponential" else 2,
                               np.array([prm.get("p0", 0), prm.get("c0", 0), 0, 0]),
                               tab if tab is not None else np.zeros((0, 2)), hh)[0] for hh in h])
        a_fac = vertex_areas(sphere.vertices, sphere.faces)[0].sum() / (4 * np.pi * R * R)
        expected = np.trapezoid(p * 2 * np.pi * R, z) * a_fac
        assert Fz == pytest.approx(expected, rel=0.03), law


def test_contact_that_never_meets_is_reported(sphere, plane):
    model = _pair_model(sphere, plane, -5.0)    # 5 mm gap
    model.steps = [Step("s", 0.01, output_interval=0.005)]
    res = run_model(model, progress=False)
    assert "never met" in res.message and "'c'" in res.message
    assert np.isnan(res.contact_cop).all() and (res.contact_area == 0).all()


def test_contact_bad_input():
    s = icosphere(5.0, subdiv=2)
    m = _pair_model(s, s, 0.0)
    m.contacts[0].master = ("plane", "nope")
    with pytest.raises(SolverError, match="no surface 'nope'"):
        compile_model(m)
    m = _pair_model(s, s, 0.0)
    m.contacts[0].params = {}
    with pytest.raises(SolverError, match="stiffness"):
        compile_model(m)


def test_sdf_band_distance_equals_brute_force_minimum():
    """The pruned band computation (triangle ball / slab ranges, ball bound against the best
    so far) gives exactly the minimum closest-point distance over all triangles at every
    node within the band (a brute force over all triangles, same closest-point routine)."""
    from numba import njit

    from kneeprep.solver.sdf import _closest_on_triangle

    @njit
    def brute(v, f, origin, h, shape, band, out):
        for i in range(shape[0]):
            for j in range(shape[1]):
                for k in range(shape[2]):
                    px, py, pz = origin[0] + i * h, origin[1] + j * h, origin[2] + k * h
                    best = np.inf
                    for t in range(f.shape[0]):
                        a, b, c = f[t, 0], f[t, 1], f[t, 2]
                        qx, qy, qz = _closest_on_triangle(px, py, pz, v[a, 0], v[a, 1], v[a, 2], v[b, 0], v[b, 1],
                                                          v[b, 2], v[c, 0], v[c, 1], v[c, 2])
                        d = np.sqrt((px - qx) ** 2 + (py - qy) ** 2 + (pz - qz) ** 2)
                        best = min(best, d)
                    out[i, j, k] = best

    rng = np.random.default_rng(5)
    s = icosphere(6.0, subdiv=2)
    v = s.vertices * (1.0 + 0.15 * rng.uniform(-1, 1, (len(s.vertices), 1)))   # bumpy, uneven triangles
    g = build_sdf(v, s.faces, spacing=0.4, band=1.5)
    d = np.empty(g.shape)
    brute(np.ascontiguousarray(v), np.ascontiguousarray(s.faces), g.origin, g.spacing, np.array(g.shape), g.band, d)
    inb = d <= g.band
    assert inb.sum() > 5000
    np.testing.assert_array_equal(np.abs(g.data[..., 0][inb]), d[inb].astype(np.float32))

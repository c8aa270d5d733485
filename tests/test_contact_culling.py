"""Exact contact culling over time (SolverParams.contact_culling, kneeprep.solver.contact):
skipped slave points provably carry no force, so culled and unculled runs are identical."""
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from test_solver_deformable import _block  # noqa: E402
from test_solver_models import icosphere, slab  # noqa: E402

from kneeprep.model.model import ContactPair, Load, Material, Model, RigidBody, Step, TriSurface  # noqa: E402
from kneeprep.solver.contact import _cull_radius  # noqa: E402
from kneeprep.solver.integrate import compute_forces  # noqa: E402
from kneeprep.solver.params import SolverParams  # noqa: E402
from kneeprep.solver.run import run_model  # noqa: E402
from kneeprep.solver.sdf import box_distance_transform, cell_gradient_max, cull_fields, sdf_query_many  # noqa: E402
from kneeprep.solver.state import compile_model  # noqa: E402

R = 10.0
K = 5.0


def _drop_model(gap=3.0, friction=0.2, duration=0.03):
    """Sphere (R 10 mm) starting ``gap`` mm above a fixed slab, driven down, sideways and
    spun by a constant force and torque (no damping): it hits at ~250 mm/s, slides and rolls."""
    sph = icosphere(R, subdiv=4, center=(0.0, 0.0, R + gap))
    ball = RigidBody("ball", 2e-3, np.array([0.0, 0.0, R + gap]), np.eye(3) * 0.08, surfaces={"s": sph})
    base = RigidBody("base", 0.0, np.zeros(3), np.zeros((3, 3)), surfaces={"top": slab(60, 60, 10, top=0.0)},
                     fixed=True)
    return Model("drop", bodies=[base, ball],
                 contacts=[ContactPair("c", ("base", "top"), ("ball", "s"), params={"stiffness": K},
                                       friction=friction)],
                 loads=[Load("push", "force", "ball", vector=np.array([8.0, -3.0, -20.0]),
                             point=np.array([0.0, 0.0, R + gap])),
                        Load("spin", "torque", "ball", vector=np.array([0.0, 40.0, 10.0]))],
                 gravity=np.zeros(3), steps=[Step("fly", duration, output_interval=0.0005)])


def _run(model, culling, **kw):
    box = {}
    res = run_model(model, progress=False, contact_culling=culling,
                    on_frame=lambda comp, t: box.__setitem__("comp", comp), **kw)
    return res, box["comp"]


def _assert_same(a, b):
    np.testing.assert_array_equal(a.time, b.time)
    np.testing.assert_array_equal(a.body_poses, b.body_poses)
    np.testing.assert_array_equal(a.contact_force, b.contact_force)
    np.testing.assert_array_equal(a.contact_area, b.contact_area)
    np.testing.assert_array_equal(a.contact_cop, b.contact_cop)
    for k in a.energy:
        np.testing.assert_array_equal(a.energy[k], b.energy[k], err_msg=k)


def test_fast_rigid_impact_culled_equals_unculled_bit_for_bit():
    m = _drop_model()
    a, ca = _run(m, True)
    b, cb = _run(m, False)
    assert a.complete and b.complete
    # the ball did hit (a wrong bound would have missed or clipped it)
    assert np.abs(a.contact_force[:, 0, 2]).max() > 1.0
    _assert_same(a, b)
    n = int(a.meta["increments"])
    nv = int(ca.contacts.v_off[-1])
    assert cb.contacts.c_nlook.sum() == 0           # unculled: counter unused
    looked = ca.contacts.c_nlook.sum()
    assert 0 < looked < 0.5 * n * nv                  # culling did skip most look-ups


def _ball_state(comp, z, R_rot=np.eye(3)):
    """Put the ball (body 1) at height z of its com, orientation R_rot about its com."""
    st, bd = comp.state, comp.bodies
    st.c[1] = [0.0, 0.0, z]
    st.Rp[1] = R_rot @ bd.Q[1]
    st.v[:] = 0.0
    st.pi[:] = 0.0


def _forces(comp):
    compute_forces(0.0, 1e-5, 0.0, comp.bodies, comp.state, comp.springs, comp.contacts, comp.loads, comp.nodes,
                   comp.gravity, 1.0)
    return comp.contacts.out[0].copy()


def test_jump_into_contact_between_calls_is_not_missed():
    """Far (radii set, all points culled), then one 3.6 mm jump to 0.6 mm overclosure: the culled
    kernel must see it.  Then a pure rotation about an off-centre com sweeps the surface into
    the slab: culled = unculled at every state."""
    sph = icosphere(R, subdiv=4, center=(0.0, 0.0, 0.0))
    # com 6 mm off the sphere centre, so a rotation about it moves the surface up/down
    ball = RigidBody("ball", 2e-3, np.array([6.0, 0.0, 0.0]), np.eye(3) * 0.08, surfaces={"s": sph})
    base = RigidBody("base", 0.0, np.zeros(3), np.zeros((3, 3)), surfaces={"top": slab(60, 60, 10, top=-R - 3.0)},
                     fixed=True)
    model = Model("jump", bodies=[base, ball],
                  contacts=[ContactPair("c", ("base", "top"), ("ball", "s"), params={"stiffness": K})],
                  gravity=np.zeros(3), steps=[Step("s", 0.01)])
    on = compile_model(model, SolverParams(contact_culling=True))
    off = compile_model(model, SolverParams(contact_culling=False))
    # com at x = 6: the sphere centre is 6 mm from the com along -x; com put at the origin,
    # so the sphere starts 3 mm above the slab
    _ball_state(on, 0.0)
    f = _forces(on)
    assert f[9] == 0.0
    cr2 = on.contacts.c_r2
    assert (cr2 > 0).mean() > 0.9            # nearly every point got a positive culling radius
    assert np.sqrt(cr2.max()) > 2.0
    states = [(-3.6, np.eye(3))]
    for ang in np.deg2rad([10.0, 30.0, 60.0, 90.0, 120.0]):
        # rotation about y through the com: the centre (6 mm along -x of it) dips by 6 sin(ang)
        c, s = np.cos(ang), np.sin(ang)
        states.append((0.0, np.array([[c, 0, -s], [0, 1, 0], [s, 0, c]])))
    hit = 0
    for z, Rr in states:
        for comp in (on, off):
            _ball_state(comp, z, Rr)
        fo, ff = _forces(on), _forces(off)
        np.testing.assert_array_equal(fo, ff)
        np.testing.assert_array_equal(on.state.F, off.state.F)
        hit += fo[9] > 0
    assert hit >= 3     # -3.6 mm jump and the larger rotations overclose


def test_option_off_looks_every_point_up():
    m = _drop_model(duration=0.002)
    comp = compile_model(m, SolverParams(contact_culling=False))
    assert comp.contacts.cull[0] == 0
    comp2 = compile_model(m)
    assert comp2.contacts.cull[0] == 1 and SolverParams().contact_culling is True
    # switched on later (the fields are built either way): same forces as the culled compile
    comp.contacts.cull[0] = 1
    for _ in range(2):
        fa, fb = _forces(comp), _forces(comp2)
        np.testing.assert_array_equal(fa, fb)
    assert comp.contacts.c_nlook.sum() == comp2.contacts.c_nlook.sum() > 0


def _hemisphere_sheet(r=8.0, n=24):
    """Open upper hemisphere sheet (a thin open surface, like the femoral cartilage): its signed
    distance jumps from -band to +band beyond the rim and behind the band."""
    th = np.linspace(0.0, np.pi / 2 * 0.9, n)
    ph = np.linspace(0.0, 2 * np.pi, 2 * n, endpoint=False)
    pts = [[0.0, 0.0, r]]
    for t in th[1:]:
        for p in ph:
            pts.append([r * np.sin(t) * np.cos(p), r * np.sin(t) * np.sin(p), r * np.cos(t)])
    pts = np.array(pts)
    faces = []
    m = len(ph)
    for j in range(m):
        faces.append([0, 1 + j, 1 + (j + 1) % m])
    for i in range(len(th) - 2):
        for j in range(m):
            a = 1 + i * m + j
            b = 1 + i * m + (j + 1) % m
            faces.append([a, a + m, b + m])
            faces.append([a, b + m, b])
    return TriSurface(pts, np.array(faces, np.int64))


def test_cell_gradient_bound_and_box_distance_transform():
    rng = np.random.default_rng(3)
    d = rng.normal(size=(6, 5, 7)).astype(np.float32)
    h = 0.5
    G = cell_gradient_max(d, h)
    # brute force: gradient of the trilinear interpolant at random points of each cell
    for (i, j, k) in [(0, 0, 0), (2, 3, 1), (4, 3, 5)]:
        c = d[i:i + 2, j:j + 2, k:k + 2].astype(float)
        best = 0.0
        for u, v, w in rng.uniform(0, 1, (4000, 3)):
            gx = ((c[1, 0, 0] - c[0, 0, 0]) * (1 - v) * (1 - w) + (c[1, 1, 0] - c[0, 1, 0]) * v * (1 - w)
                  + (c[1, 0, 1] - c[0, 0, 1]) * (1 - v) * w + (c[1, 1, 1] - c[0, 1, 1]) * v * w) / h
            gy = ((c[0, 1, 0] - c[0, 0, 0]) * (1 - u) * (1 - w) + (c[1, 1, 0] - c[1, 0, 0]) * u * (1 - w)
                  + (c[0, 1, 1] - c[0, 0, 1]) * (1 - u) * w + (c[1, 1, 1] - c[1, 0, 1]) * u * w) / h
            gz = ((c[0, 0, 1] - c[0, 0, 0]) * (1 - u) * (1 - v) + (c[1, 0, 1] - c[1, 0, 0]) * u * (1 - v)
                  + (c[0, 1, 1] - c[0, 1, 0]) * (1 - u) * v + (c[1, 1, 1] - c[1, 1, 0]) * u * v) / h
            best = max(best, np.sqrt(gx * gx + gy * gy + gz * gz))
        assert best <= G[i, j, k] * (1 + 1e-12)
        assert best > 0.9 * G[i, j, k]           # the corner maximum is (nearly) reached
    mask = rng.uniform(size=(7, 6, 5)) > 0.93
    W = box_distance_transform(mask, 2.0)
    idx = np.argwhere(mask)
    for p in np.ndindex(mask.shape):
        gap = np.maximum(np.abs(idx - np.array(p)) - 1, 0)
        assert W[p] == pytest.approx(2.0 * np.sqrt((gap ** 2).sum(1)).min())


@pytest.mark.parametrize("skip", [0.0, 0.4])
def test_certified_radius_holds_on_an_open_sheet(skip):
    """The core guarantee on a grid with sign jumps (open sheet): every grid point closer than
    the culling radius r of a point has interpolated distance > skip.  A radius from the
    regular-cell Lipschitz bound alone (ignoring the jumps) breaks it."""
    s = _hemisphere_sheet()
    model = Model("sheet", bodies=[RigidBody("m", 0.0, np.zeros(3), np.zeros((3, 3)), surfaces={"s": s}, fixed=True),
                                   RigidBody("b", 1e-3, np.zeros(3), np.eye(3), surfaces={"s": icosphere(2.0, 1)})],
                  contacts=[ContactPair("c", ("m", "s"), ("b", "s"), law="exponential",
                                        params={"p0": 1.0, "c0": skip})] if skip > 0 else
                  [ContactPair("c", ("m", "s"), ("b", "s"), params={"stiffness": K})],
                  steps=[Step("s", 0.01)])
    comp = compile_model(model, SolverParams(sdf_spacing=0.5, sdf_band=2.0))
    cp = comp.contacts
    g = comp.sdf_grids[0]
    w_irr, lip = cull_fields(g)
    assert (w_irr == 0).any() and lip <= 1.25        # the sheet does have irregular cells
    nx, ny, nz = g.shape
    rng = np.random.default_rng(7)
    lo, hi = g.origin - 1.0, g.origin + (np.array(g.shape) - 1) * g.spacing + 1.0
    x = rng.uniform(lo, hi, (3000, 3))
    bad_naive = 0
    checked = 0
    tmp = np.empty((1, 4))
    for p in x:
        r = _cull_radius(cp.blocks, cp.bid, nx, ny, nz, g.origin[0], g.origin[1], g.origin[2], 1.0 / g.spacing,
                         p[0], p[1], p[2], skip, cp.coarse, cp.c_off[0], cp.c_shape[0, 1], cp.c_shape[0, 2],
                         cp.c_zb, cp.w_irr, cp.w_off[0], cp.lip[0, 0])
        dirs = rng.normal(size=(40, 3))
        dirs /= np.linalg.norm(dirs, axis=1)[:, None]
        out = np.empty((len(dirs), 4))
        # naive radius from the Lipschitz bound only (no jump avoidance)
        sdf_query_many(g.data, g.origin, g.spacing, p[None], tmp)
        if np.isfinite(tmp[0, 0]) and tmp[0, 0] > skip:
            rn = (tmp[0, 0] - skip) / lip
            yn = p + dirs * rn * 0.99
            sdf_query_many(g.data, g.origin, g.spacing, yn, out)
            bad_naive += int((out[np.isfinite(out[:, 0]), 0] <= skip).any())
        if r <= 0.0:
            continue
        # random points inside the ball, biased to its surface
        ys = p + dirs * (r * rng.uniform(0.7, 1.0, (40, 1)))
        sdf_query_many(g.data, g.origin, g.spacing, ys, out)
        inside = np.isfinite(out[:, 0])
        checked += inside.sum()
        assert (out[inside, 0] > skip).all()
    assert checked > 10000
    assert bad_naive > 0


def test_hex_node_slaves_culled_equals_unculled_with_interference():
    """Deformable block (hex nodes as slave points), one bottom edge row starting 0.3 mm inside
    a rigid base, the rest 1 mm above it, pulled down by (strong) gravity: interference shrink
    and contact of approaching nodes, culled = unculled bit for bit."""
    pytest.importorskip("kneeprep.solver.hex")
    block = _block(nx=3, ny=3, nz=2, lz=5.0)
    block.nodes[:, 2] += 1.0          # bottom 1 mm above the base ...
    block.nodes[:4, 2] -= 1.3         # ... except one edge row, 0.3 mm inside
    base = RigidBody("base", 0.0, np.zeros(3), np.zeros((3, 3)), surfaces={"top": slab(40, 40, 10, top=0.0)},
                     fixed=True)
    m = Model("blk", bodies=[base], hex_bodies=[block],
              materials=[Material("soft", "linear_elastic", 1e-9, {"E": 10.0, "nu": 0.3})],
              contacts=[ContactPair("base_block", ("base", "top"), ("block", "bottom"), params={"stiffness": 200.0})],
              gravity=np.array([0.0, 0.0, -9810.0 * 50]),
              steps=[Step("press", 0.02, damping=2000.0, output_interval=0.002)])
    a, ca = _run(m, True, interference_time=0.005)
    b, cb = _run(m, False, interference_time=0.005)
    assert a.complete and b.complete
    assert np.abs(a.contact_force[:, 0, 2]).max() > 0.01
    _assert_same(a, b)
    np.testing.assert_array_equal(a.hex_positions["block"], b.hex_positions["block"])
    assert ca.contacts.c_nlook.sum() > 0


def test_nan_pose_is_looked_up_safely_and_not_culled():
    """A NaN state (caught by the run's periodic check) must neither index the grid with a NaN
    nor leave a culling radius behind: every point gets "no guarantee"."""
    model = _drop_model(duration=0.002)
    comp = compile_model(model)
    _forces(comp)
    assert (comp.contacts.c_r2 > 0).any()
    comp.state.c[1] = np.nan
    f = _forces(comp)
    assert f[9] == 0.0
    assert (comp.contacts.c_r2 == -1.0).all()
    assert np.isneginf(comp.contacts.c_anchor[:, 3]).all()

"""Hex bodies in the stepper: initial-overclosure shrink (SolverParams.interference), element
density mass scaling, the Gershgorin form of the spring time-step bound and the compiled hex
loop (kneeprep.solver.run, timestep, contact)."""
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from test_solver_deformable import _block  # noqa: E402
from test_solver_models import slab  # noqa: E402

from kneeprep.model.model import ContactPair, Endpoint, Material, Model, RigidBody, Spring, Step  # noqa: E402
from kneeprep.solver.run import run_model  # noqa: E402

K = 200.0       # MPa/mm, linear pressure-overclosure slope
H0 = 0.3        # mm, initial overclosure of the block's bottom face


def _sunk_block_model(duration=0.05, damping=3000.0, h0=H0):
    """10 x 10 x 5 mm block whose bottom face starts h0 inside a fixed rigid base; no gravity,
    no loads: the only thing that moves it is the contact."""
    block = _block(nx=3, ny=3, nz=2, lz=5.0)
    block.nodes[:, 2] -= h0
    base = RigidBody("base", 0.0, np.zeros(3), np.zeros((3, 3)), surfaces={"top": slab(40, 40, 10, top=0.0)},
                     fixed=True)
    return Model("sunk", bodies=[base], hex_bodies=[block],
                 materials=[Material("soft", "linear_elastic", 1e-9, {"E": 10.0, "nu": 0.3})],
                 contacts=[ContactPair("base_block", ("base", "top"), ("block", "bottom"), params={"stiffness": K})],
                 gravity=np.zeros(3), steps=[Step("settle", duration, damping=damping, output_interval=0.005)])


def test_interference_shrink_resolves_the_overclosure_and_books_its_work():
    pytest.importorskip("kneeprep.solver.hex")
    m = _sunk_block_model()
    res = run_model(m, progress=False, interference_time=0.02)
    assert res.complete
    assert "base_block: 16 points, max 0.3 mm" in res.meta["interference"]
    # t = 0: the offset cancels the overclosure, no force
    assert abs(res.contact_force[0, 0, 2]) < 1e-9
    # at rest after the shrink: no load on the block, so no penetration is left
    bottom = res.hex_positions["block"][-1][m.hex_bodies[0].node_sets["bottom"], 2]
    assert np.abs(bottom).max() < 1e-3
    assert abs(res.contact_force[-1, 0, 2]) < 0.05 * K * H0 * 100.0 * 1e-2
    # the offsets' work went into motion and was dissipated: the balance closes to 1 %
    W = res.energy["external_work"][-1]
    assert W > 0.0
    bal = res.energy["balance"]
    assert abs(bal[-1] - bal[0]) < 0.01 * W


def test_overclosure_beyond_the_exact_band_widens_it():
    """1.2 mm deep start with sdf_band 1 mm: the grid would clamp the overclosure at 1 mm, so the
    band is widened (x1.6 steps, reported) and the block still ends at rest on the base."""
    pytest.importorskip("kneeprep.solver.hex")
    m = _sunk_block_model(h0=1.2)
    res = run_model(m, progress=False, interference_time=0.02, sdf_band=1.0)
    assert res.complete
    assert res.meta["sdf_band"].startswith("sdf_band 1 -> 2.56 mm")
    assert "max 1.2 mm" in res.meta["interference"]
    bottom = res.hex_positions["block"][-1][m.hex_bodies[0].node_sets["bottom"], 2]
    assert np.abs(bottom).max() < 1e-3


def test_without_shrink_the_full_penalty_acts_at_t0():
    pytest.importorskip("kneeprep.solver.hex")
    from kneeprep.errors import SolverError
    m = _sunk_block_model(duration=0.005)
    try:     # 6 kN on a 0.5 g block: it is shot off the base (the energy check may stop the run)
        res = run_model(m, progress=False, interference="none")
    except SolverError as e:
        res = e.results
    # frame 0 (before any motion): p = K H0 over the 100 mm^2 face
    assert res.contact_force[0, 0, 2] == pytest.approx(K * H0 * 100.0, rel=1e-6)


def test_compiled_hex_loop_equals_python_loop():
    pytest.importorskip("kneeprep.solver.hex")
    m = _sunk_block_model(duration=0.01)
    a = run_model(m, progress=False, interference_time=0.02, compiled_hex=True)
    b = run_model(m, progress=False, interference_time=0.02, compiled_hex=False)
    np.testing.assert_allclose(a.hex_positions["block"], b.hex_positions["block"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(a.energy["balance"], b.energy["balance"], rtol=1e-12, atol=1e-9)


def test_element_mass_scaling_adds_mass_only_around_small_elements():
    """A block with a thin (0.2 mm) bottom layer under a thick (4.8 mm) one: mass scaling to a
    target above the thin elements' step scales those elements only; the top nodes (thick
    elements only) keep their physical mass; every element's scaled step meets the target."""
    pytest.importorskip("kneeprep.solver.hex")
    from kneeprep.solver.params import SolverParams
    from kneeprep.solver.state import compile_model
    from kneeprep.solver.timestep import hex_element_dt, stable_step
    m = _sunk_block_model()
    h = m.hex_bodies[0]
    z = h.nodes[:, 2] + H0
    h.nodes[:, 2] = np.where(np.isclose(z, 2.5), 0.2, z)          # middle layer of nodes down to 0.2 mm
    comp = compile_model(m, SolverParams())
    dt0 = hex_element_dt(comp)[0]
    thin = h.nodes[h.elements, 2].min(axis=1) < 0.1
    assert dt0[thin].max() < 0.2 * dt0[~thin].min()
    target = 0.5 * 0.8 * dt0[~thin].min()           # thick elements already meet it
    sdt = stable_step(comp, target_dt=target)
    assert sdt.dt == pytest.approx(target)
    scaled = hex_element_dt(comp)[0]
    assert np.all(0.8 * scaled >= target * (1 - 1e-9))
    np.testing.assert_allclose(scaled[~thin], dt0[~thin])         # thick elements untouched
    top = np.nonzero(np.isclose(h.nodes[:, 2], 5.0 - H0))[0]
    np.testing.assert_allclose(1.0 / comp.nodes.inv_m[top], comp.nodes.m_phys[top], rtol=1e-12)
    bottom = h.node_sets["bottom"]
    assert np.all(1.0 / comp.nodes.inv_m[bottom] > 10 * comp.nodes.m_phys[bottom])
    # far less than scaling the whole body by the thin elements' factor
    f_uniform = (target / (0.8 * dt0.min())) ** 2
    assert sdt.added_mass < 0.5 * (f_uniform - 1.0) * comp.nodes.m_phys.sum()


def test_spring_bounds_body_pair_exact_and_body_node_gershgorin():
    """Linear springs through the centres (no lever arm).  Between two free bodies both get the
    exact pair value k (1/m_a + 1/m_b); between a heavy body and a light hex node the rows are
    k (w_i + sqrt(w_a w_b)) (their maximum still covers the pair's k (w_a + w_b)), so the body is
    not charged the node's 1/m."""
    pytest.importorskip("kneeprep.solver.hex")
    from kneeprep.solver.params import SolverParams
    from kneeprep.solver.state import compile_model
    from kneeprep.solver.timestep import omega2_terms
    ma, mb, k = 1e-3, 1e-6, 50.0
    A = RigidBody("a", ma, np.zeros(3), np.eye(3) * 1.0)
    B = RigidBody("b", mb, np.array([10.0, 0, 0]), np.eye(3) * 1e-3)
    s = Spring("s", "s", "linear", Endpoint("a", np.zeros(3)), Endpoint("b", np.array([10.0, 0, 0])),
               stiffness=k, slack_length=10.0)
    m = Model("two", bodies=[A, B], springs=[s], gravity=np.zeros(3), steps=[Step("s", 0.01)])
    comp = compile_model(m, SolverParams())
    om_b, _, _, _ = omega2_terms(comp)
    for b in ("a", "b"):
        assert om_b[comp.body_index[b]] == pytest.approx(k * (1 / ma + 1 / mb), rel=1e-9)
    # heavy body + a node of a light hex block, spring along x from the body's centre
    block = _block(nx=1, ny=1, nz=1, lx=1.0, ly=1.0, lz=1.0)
    nd = 0
    xn = block.nodes[nd]
    C = RigidBody("c", ma, xn - np.array([10.0, 0, 0]), np.eye(3) * 1.0)
    s2 = Spring("s2", "s2", "linear", Endpoint("c", C.com.copy()), Endpoint("block", xn.copy(), node=nd),
                stiffness=k, slack_length=10.0)
    m2 = Model("body_node", bodies=[C], hex_bodies=[block], springs=[s2], gravity=np.zeros(3),
               materials=[Material("soft", "linear_elastic", 1e-9, {"E": 10.0, "nu": 0.3})], steps=[Step("s", 0.01)])
    comp2 = compile_model(m2, SolverParams())
    om_b, om_n, _, _ = omega2_terms(comp2)
    wn = comp2.nodes.inv_m[nd]
    cross = np.sqrt(wn / ma)
    assert om_b[comp2.body_index["c"]] == pytest.approx(k * (1 / ma + cross), rel=1e-9)
    assert om_n[nd] == pytest.approx(k * (wn + cross), rel=1e-9)
    assert max(om_b.max(), om_n.max()) >= k * (1 / ma + wn)
    assert om_b[comp2.body_index["c"]] < 0.05 * k * wn

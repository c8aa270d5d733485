"""The laxity suite on the lenhart2015 knee: case definitions (dofs, angles, load sizes, axes,
units) and, slow, the sign and size of the IE response to the +-8 N m torque."""
import numpy as np
import pytest

from kneeprep.experiments.laxity import DEFAULT_FLEXION, laxity_cases


def test_suite_cases_cover_the_three_dofs_at_four_angles():
    cases = laxity_cases()
    assert [c.dof for c in cases] == ["ap", "vv", "ie"]
    for c in cases:
        assert c.flexion_deg == list(DEFAULT_FLEXION) == [0.0, 30.0, 60.0, 90.0]


@pytest.fixture(scope="module")
def tf_model():
    from kneeprep.model.assemble import build_lenhart2015_model
    return build_lenhart2015_model(patella=False)


def test_ie_torque_is_8_Nm_about_the_tibial_long_axis_external_positive(tf_model):
    """Right knee, model frame +x anterior, +y superior, +z lateral: external rotation of the
    tibia turns its anterior (+x) towards lateral (+z), a rotation about -y; 8 N m = 8000 N mm,
    a free couple carried in the tibia frame; VV 10 N m about lateral x superior, valgus (the
    distal tibia moving laterally) positive; AP 80 N anterior."""
    from kneeprep.model.loads import make_case
    c_ie, c_vv, c_ap = (make_case(tf_model, c) for c in laxity_cases(("ie", "vv", "ap")))
    ie = next(ld for ld in c_ie.loads if ld.name == "laxity_external_torque")
    assert ie.kind == "torque" and ie.frame == "tibia" and ie.body == "tibia"
    assert ie.magnitude == pytest.approx(8000.0)
    np.testing.assert_allclose(ie.vector, [0.0, -1.0, 0.0], atol=1e-9)
    # a small rotation about the vector moves +x towards +z (external for a right knee)
    w = np.radians(1.0) * np.asarray(ie.vector)
    assert np.cross(w, [1.0, 0.0, 0.0])[2] > 0
    vv = next(ld for ld in c_vv.loads if ld.name == "laxity_valgus_torque")
    assert vv.magnitude == pytest.approx(10000.0)
    # valgus axis lateral x superior = z x y = -x; a rotation about it moves the distal tibia (-y)
    # laterally (+z): valgus of a right knee (the knee opens medially)
    np.testing.assert_allclose(vv.vector, [-1.0, 0.0, 0.0], atol=1e-9)
    assert np.cross(np.asarray(vv.vector), [0.0, -1.0, 0.0])[2] > 0
    ap = next(ld for ld in c_ap.loads if ld.name == "laxity_anterior_force")
    assert ap.magnitude == pytest.approx(80.0)
    np.testing.assert_allclose(ap.vector, [1.0, 0.0, 0.0], atol=1e-9)


@pytest.mark.slow
def test_ie_laxity_at_30_deg_sign_and_load(tf_model):
    """Fast-timing IE test at 30 deg: the applied moment reaches +-8 N m about the tibial axis,
    the external torque rotates the tibia externally and the internal one internally (from the
    unloaded pose), and the tibia is at rest at the load peaks (kinetic energy < 0.1 % of the work)."""
    from kneeprep.experiments.laxity import envelope
    from kneeprep.experiments.runner import FAST_TIMING
    from kneeprep.model.loads import make_case
    from kneeprep.model.params import LaxityCase
    from kneeprep.post.tables import kinematics_table
    from kneeprep.solver.run import run_model
    m = make_case(tf_model, LaxityCase(name="ie30", dof="ie", flexion_deg=[30.0], **FAST_TIMING))
    res = run_model(m, progress=False)
    assert res.complete
    tab = kinematics_table(m, res, "right")
    assert tab["applied_external_Nm"].max() == pytest.approx(8.0, rel=0.01)
    assert tab["applied_external_Nm"].min() == pytest.approx(-8.0, rel=0.01)
    e = envelope(tab, "ie", [30.0])
    assert e["rel_pos"][0] > 5.0 and e["rel_neg"][0] < -5.0
    assert abs(e["flexion_deg"][0] - 30.0) < 1e-9
    # at the load peaks (where the envelope is read) the tibia is at rest; near zero load it
    # snaps through the ~20 deg neutral zone (docs/experiments.md), so not everywhere
    peak = np.abs(tab["applied_external_Nm"]) >= 0.99 * 8.0
    assert peak.sum() >= 2
    assert np.max(np.abs(res.energy["kinetic"][peak])) < 1e-3 * abs(res.energy["external_work"][-1])

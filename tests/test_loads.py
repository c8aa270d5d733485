"""Load cases: directions and signs, timelines, the peer protocol against its own input files."""
import csv

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from kneeprep.errors import KneeprepError
from kneeprep.model.loads import directions, make_case
from kneeprep.model.params import LaxityCase

from kneeprep.model.assemble import LENHART2015_DIR

PEER = LENHART2015_DIR / "reference_simulations" / "anterior_laxity"
MRI = LENHART2015_DIR / "measured" / "dynamic_mri" / "kfec_elastic.csv"


@pytest.fixture(scope="module")
def base():
    from kneeprep.model.assemble import build_lenhart2015_model
    return build_lenhart2015_model()


def _amp(m, name):
    a = m.amplitude(name)
    return lambda t: np.interp(t, a.time, a.value)


def _step_ends(m):
    ends, t = {}, 0.0
    for s in m.steps:
        t += s.duration
        ends[s.name] = t
    return ends


def _rot(axis, angle, v):
    return Rotation.from_rotvec(np.asarray(axis) * angle).apply(v)


def test_anatomical_directions_right_knee(base):
    d = directions(base, "right")
    # flexion: a positive rotation about the axis moves the ankle (tibia distal) posteriorly
    assert _rot(d["flexion_axis"], 0.1, [0, -300, 0])[0] < -20
    # valgus moves the ankle laterally (+z for the right knee); external turns anterior to lateral
    assert _rot(d["valgus"], 0.1, [0, -300, 0])[2] > 20
    assert _rot(d["external"], 0.1, [1, 0, 0])[2] > 0.05
    dl = directions(base, "left")
    assert np.allclose(dl["lateral"], -d["lateral"]) and np.allclose(dl["valgus"], -d["valgus"])


@pytest.mark.parametrize("dof,kind,peak", [("ap", "force", 80.0), ("vv", "torque", 10000.0), ("ie", "torque", 8000.0)])
def test_laxity_case_timeline(base, dof, kind, peak):
    case = LaxityCase(name=f"lax_{dof}", dof=dof, flexion_deg=[0, 30, 60])
    m = make_case(base, case)
    ends = _step_ends(m)
    assert m.total_time() == pytest.approx(case.settle + 3 * (case.flex_time + case.hold_time + 4 * case.ramp_time))
    flex = _amp(m, f"lax_{dof}_flexion")
    load = _amp(m, f"lax_{dof}_load")
    for a in (0, 30, 60):
        assert flex(ends[f"hold_{a}deg"]) == pytest.approx(np.radians(a))
        assert load(ends[f"hold_{a}deg"]) == pytest.approx(0.0)
        assert load(ends[f"load_pos_{a}deg"]) == pytest.approx(1.0)
        assert load(ends[f"load_neg_{a}deg"]) == pytest.approx(-1.0)
        assert load(ends[f"unload_{a}deg"]) == pytest.approx(0.0)
    ld = [x for x in m.loads if x.kind == kind and x.name.startswith("laxity")][0]
    assert ld.magnitude == pytest.approx(peak) and ld.frame == "tibia"
    fl = [x for x in m.loads if x.kind == "prescribed_rotation"][0]
    assert fl.body == "tibia" and fl.relative_to == "femur"
    if dof == "ap":
        d = directions(base, "right")
        assert np.dot(ld.point - d["joint_line"], d["superior"]) == pytest.approx(-300.0)
        np.testing.assert_allclose(ld.vector, [1, 0, 0], atol=1e-12)
    assert not base.loads and not base.steps  # base untouched


def test_peer_anterior_laxity_matches_its_inputs(base):
    m = make_case(base, {"kind": "anterior_laxity_peer", "name": "peer",
                         "load_file": PEER / "external_loads.csv"})
    with open(PEER / "prescribed_coordinates.csv") as fh:
        rows = [r for r in csv.reader(fh) if not r[0].startswith("#")]
    head, data = rows[0], np.array(rows[1:], float)
    t, knee = data[:, 0], data[:, head.index("knee_flex_r_deg")]
    flex = _amp(m, "peer_flexion")
    assert np.max(np.abs(np.degrees(flex(t)) - knee)) < 0.05
    with open(PEER / "external_loads.csv") as fh:
        rows = [r for r in csv.reader(fh) if not r[0].startswith("#")]
    head, data = rows[0], np.array(rows[1:], float)
    force = _amp(m, "peer_force")
    ld = [x for x in m.loads if x.name == "anterior_force"][0]
    np.testing.assert_allclose(ld.magnitude * force(data[:, 0]), data[:, head.index("tibia_proximal_r_force_vx_N")],
                               atol=1e-6)
    np.testing.assert_allclose(ld.point, [0, -100, 0])
    assert m.total_time() == pytest.approx(3.0)


def test_dynamic_mri_and_passive_flexion(base):
    m = make_case(base, {"kind": "dynamic_mri", "name": "mri",
                         "protocol": MRI})
    with open(MRI) as fh:
        rows = [r for r in csv.reader(fh) if not r[0].startswith("#")]
    head, data = rows[0], np.array(rows[1:], float)
    flex = _amp(m, "mri_flexion")
    np.testing.assert_allclose(np.degrees(flex(0.2 + data[:, 0])), data[:, 1], atol=1e-9)
    f = [x for x in m.loads if x.name == "protocol_tibial_force"][0]
    F = _amp(m, "mri_force")(0.2 + data[:, 0])[:, None] * f.vector[None, :] * f.magnitude
    np.testing.assert_allclose(F[:, 0], data[:, head.index("tibia_r_force_vx_N")], atol=1e-9)
    np.testing.assert_allclose(f.point, [6.0, -350.0, 0.0])
    p = make_case(base, {"kind": "passive_flexion", "name": "pf", "max_flexion_deg": 90})
    assert _amp(p, "pf_flexion")(p.total_time()) == pytest.approx(np.pi / 2)


def test_gait_case_default_profile(base):
    m = make_case(base, {"kind": "gait", "name": "gait", "ankle_ml_control": "load"})
    names = {x.name for x in m.loads}
    assert {"quadriceps", "hip_vertical", "ankle_flexion_torque", "ankle_ie_torque", "ankle_ml_force",
            "knee_flexion"} <= names
    q = [x for x in m.loads if x.name == "quadriceps"][0]
    assert q.kind == "actuator" and q.body == "patella" and q.relative_to == "femur"
    exc = _amp(m, "gait_quad_excursion")
    # first-guess excursion = -40 mm x flexion (rad, from the reference pose): at the swing peak (~60 deg) the
    # quadriceps has lengthened ~41 mm
    assert exc(m.total_time() * 0 + 0.2 + 0.72) == pytest.approx(-40 * np.radians(59.49), rel=0.02)
    d = directions(base, "right")
    ie = [x for x in m.loads if x.name == "ankle_ie_torque"][0]
    assert np.dot(ie.vector * ie.magnitude, -d["external"]) == pytest.approx(1000.0)  # + = internal, N m -> N mm
    # the rig chain (kneeprep.model.loads.gait_case): the hip load pushes the sled down, the femur is free
    hip = [x for x in m.loads if x.name == "hip_vertical"][0]
    assert hip.body == "hip_sled" and np.dot(hip.vector, d["superior"]) < -0.99
    assert not m.body("femur").fixed and base.body("femur").fixed
    assert sum(x.name.startswith("hip_slider.") for x in m.loads) == 5
    assert sum(x.name.startswith("hip_hinge.") for x in m.loads) == 5
    assert sum(x.name.startswith("ankle_joint.") for x in m.loads) == 2
    held = make_case(base, {"kind": "gait", "name": "gait", "ankle_ml_control": "displacement",
                            "flexion_control": "quadriceps"})
    assert sum(x.name.startswith("ankle_joint.") for x in held.loads) == 3
    assert "ankle_ml_force" not in {x.name for x in held.loads} and "knee_flexion" not in {x.name for x in held.loads}
    with pytest.raises(KneeprepError, match="already has steps"):
        make_case(m, {"kind": "passive_flexion", "name": "again"})

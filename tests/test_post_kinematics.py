"""Grood-Suntay kinematics: analytic poses, anatomical signs, mirroring, and two independent checks."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation as Rot

from kneeprep.errors import KneeprepError
from kneeprep.post import frames
from kneeprep.post.kinematics import TF_COLUMNS, compose_grood_suntay, grood_suntay, patellofemoral

SIDES = ("right", "left")


def _random_femur(n, seed):
    rng = np.random.default_rng(seed)
    F = np.tile(np.eye(4), (n, 1, 1))
    F[:, :3, :3] = Rot.random(n, random_state=seed).as_matrix()
    F[:, :3, 3] = rng.normal(0, 80, (n, 3))
    return F


def _random_gs(n, seed):
    rng = np.random.default_rng(seed + 100)
    return (rng.uniform(-20, 140, n), rng.uniform(-30, 30, n), rng.uniform(-50, 50, n),
            rng.normal(0, 8, n), rng.normal(0, 8, n), rng.normal(0, 15, n))


def _scipy_forward(F, gs, side):
    """Second derivation, written without kneeprep: GS rotation = intrinsic Z-X-Y Euler sequence of
    R_f^T R_t, translations rebuilt on e1 = z_f, e2 = R_f Rz(a) x, e3 = y_t."""
    fl, vv, ie, ml, ap, si = gs
    sgn = 1.0 if side == "left" else -1.0
    a, b, c = -np.radians(fl), sgn * np.radians(vv), sgn * np.radians(ie)
    Rrel = Rot.from_euler("ZXY", np.c_[a, b, c]).as_matrix()
    Rf = F[:, :3, :3]
    Rt = Rf @ Rrel
    e1 = Rf[:, :, 2]
    e2 = np.einsum("nij,nj->ni", Rf @ Rot.from_euler("Z", a[:, None]).as_matrix(), np.tile([1.0, 0, 0], (len(a), 1)))
    e3 = Rt[:, :, 1]
    q1 = ml if side == "right" else -ml
    T = np.tile(np.eye(4), (len(a), 1, 1))
    T[:, :3, :3] = Rt
    T[:, :3, 3] = F[:, :3, 3] + q1[:, None] * e1 + ap[:, None] * e2 + si[:, None] * e3
    return T


@pytest.mark.parametrize("side", SIDES)
def test_pure_flexion_and_identity(side):
    F = np.eye(4)
    for ang in (0.0, 30.0, 90.0, -5.0):
        # flexion: the tibia's anterior axis turns towards inferior (rotation about -z for both sides,
        # z pointing right): a right-hand rotation about -z by ang
        T = np.eye(4)
        T[:3, :3] = Rot.from_rotvec(np.radians(ang) * np.array([0, 0, -1.0])).as_matrix()
        out = grood_suntay(F, T, side)
        assert out["tf_flexion_deg"][0] == pytest.approx(ang, abs=1e-12)
        for k in TF_COLUMNS[1:]:
            assert out[k][0] == pytest.approx(0.0, abs=1e-12)


def _right_knee_landmarks():
    """A right knee in a model frame with x anterior, y superior, z lateral (= right), mm."""
    return dict(me=np.array([0, 0, -40.0]), le=np.array([0, 0, 40.0]), hip=np.array([0, 420.0, 0]),
                mp=np.array([0, -10, -25.0]), lp=np.array([0, -10, 25.0]), mm=np.array([0, -400, -30.0]),
                lm=np.array([0, -400, 30.0]))


def _frames_from(lm, side):
    Tf = frames.femur_frame(lm["me"], lm["le"], side, hip_centre=lm["hip"])
    Tt = frames.tibia_frame(side, medial_plateau=lm["mp"], lateral_plateau=lm["lp"], medial_malleolus=lm["mm"],
                            lateral_malleolus=lm["lm"])
    return Tf, Tt


def _move_tibia(lm, R, t, centre):
    out = dict(lm)
    for k in ("mp", "lp", "mm", "lm"):
        out[k] = centre + R @ (lm[k] - centre) + t
    return out


def test_anatomical_signs_right_knee():
    lm = _right_knee_landmarks()
    centre = np.array([0, -10.0, 0])
    # valgus: the ankle moves laterally (+z for a right knee) -> rotation about +x (anterior) by negative angle
    R = Rot.from_rotvec(np.radians(-6) * np.array([1.0, 0, 0])).as_matrix()
    out = grood_suntay(*_frames_from(_move_tibia(lm, R, np.zeros(3), centre), "right"), "right")
    assert (R @ np.array([0, -390.0, 0]))[2] > 0          # the ankle did move laterally
    assert out["tf_valgus_deg"][0] == pytest.approx(6.0, abs=1e-9)
    # external rotation: the tibial tuberosity (anterior) turns laterally
    R = Rot.from_rotvec(np.radians(-10) * np.array([0, 1.0, 0])).as_matrix()
    assert (R @ np.array([1.0, 0, 0]))[2] > 0
    out = grood_suntay(*_frames_from(_move_tibia(lm, R, np.zeros(3), centre), "right"), "right")
    assert out["tf_external_deg"][0] == pytest.approx(10.0, abs=1e-9)
    # anterior drawer 5 mm, lateral shift 2 mm, distraction -3 mm
    out = grood_suntay(*_frames_from(_move_tibia(lm, np.eye(3), np.array([5.0, -3.0, 2.0]), centre), "right"), "right")
    assert out["tf_anterior_mm"][0] == pytest.approx(5.0, abs=1e-9)
    assert out["tf_lateral_mm"][0] == pytest.approx(2.0, abs=1e-9)
    assert out["tf_superior_mm"][0] == pytest.approx(-13.0, abs=1e-9)   # origins 10 mm apart at rest


def test_left_knee_is_mirror_of_right():
    """Mirror all landmarks and motion through the sagittal plane: a left knee doing the same anatomical
    motion must give identical Grood-Suntay values."""
    rng = np.random.default_rng(3)
    lm = _right_knee_landmarks()
    M = np.diag([1.0, 1.0, -1.0])
    centre = np.array([0, -10.0, 0])
    for _ in range(20):
        R = Rot.from_rotvec(rng.normal(0, 0.4, 3)).as_matrix()
        t = rng.normal(0, 5, 3)
        moved = _move_tibia(lm, R, t, centre)
        right = grood_suntay(*_frames_from(moved, "right"), "right")
        mirrored = {k: M @ v for k, v in moved.items()}
        left = grood_suntay(*_frames_from(mirrored, "left"), "left")
        for k in TF_COLUMNS:
            assert left[k][0] == pytest.approx(right[k][0], abs=1e-9), k


@pytest.mark.parametrize("side", SIDES)
def test_round_trip_against_scipy_euler_derivation(side):
    n = 500
    F = _random_femur(n, 7)
    gs = _random_gs(n, 7)
    T = _scipy_forward(F, gs, side)
    out = grood_suntay(F, T, side)
    for k, v in zip(TF_COLUMNS, gs):
        np.testing.assert_allclose(out[k], v, rtol=0, atol=1e-9, err_msg=k)
    # and kneeprep's own forward composition rebuilds the same frames
    T2 = compose_grood_suntay(F, *gs, side)
    np.testing.assert_allclose(T2, T, rtol=0, atol=1e-9)
    # patellofemoral uses the same sequence with renamed outputs
    pf = patellofemoral(F, T, side)
    np.testing.assert_allclose(pf["pf_lateral_spin_deg"], gs[1], atol=1e-9)
    np.testing.assert_allclose(pf["pf_lateral_tilt_deg"], gs[2], atol=1e-9)


@pytest.mark.parametrize("side", SIDES)
def test_against_grood_suntay_package(side):
    """The PyPI `grood-suntay` package (F. Magnani, MIT) takes T21 = inv(T_tib) T_fem (femur relative to
    tibia). Its angles equal ours for a right knee (ours mirror for a left knee); its
    `joint_basis_translation` is the oblique e2/e3/e1 decomposition of the tibia->femur vector, i.e.
    minus our floating (q2, q3, q1); its reported AP/PD/ML are orthogonal projections of that vector
    (minus our "projected" option), not Grood-Suntay's decomposition."""
    gsp = pytest.importorskip("grood_suntay", reason="pip install grood-suntay (test extra) for this check")
    n = 300
    F = _random_femur(n, 11)
    gs = _random_gs(n, 11)
    T = _scipy_forward(F, gs, side)
    ours = grood_suntay(F, T, side)
    proj = grood_suntay(F, T, side, translation="projected")
    r = gsp.calculate(np.linalg.solve(T, F))
    sgn = 1.0 if side == "right" else -1.0
    np.testing.assert_allclose(ours["tf_flexion_deg"], r.flexion_extension_deg, atol=1e-9)
    np.testing.assert_allclose(ours["tf_valgus_deg"], sgn * r.ab_adduction_deg, atol=1e-9)
    np.testing.assert_allclose(ours["tf_external_deg"], sgn * r.internal_external_rotation_deg, atol=1e-9)
    h = r.joint_basis_translation
    np.testing.assert_allclose(ours["tf_anterior_mm"], -h[:, 0], atol=1e-9)
    np.testing.assert_allclose(ours["tf_superior_mm"], -h[:, 1], atol=1e-9)
    np.testing.assert_allclose(ours["tf_lateral_mm"], -sgn * h[:, 2], atol=1e-9)
    np.testing.assert_allclose(proj["tf_anterior_mm"], -r.anterior_posterior, atol=1e-9)
    np.testing.assert_allclose(proj["tf_superior_mm"], -r.proximal_distal, atol=1e-9)
    np.testing.assert_allclose(proj["tf_lateral_mm"], -sgn * r.medial_lateral, atol=1e-9)


def test_translation_conventions_differ_with_valgus():
    """At zero valgus the floating and projected conventions agree; with valgus they differ by ~sin(b) x offset."""
    F = np.eye(4)
    T0 = compose_grood_suntay(F, 20.0, 0.0, 5.0, 3.0, 4.0, -20.0, "right")
    a = grood_suntay(F, T0, "right")
    b = grood_suntay(F, T0, "right", translation="projected")
    for k in ("tf_lateral_mm", "tf_anterior_mm", "tf_superior_mm"):
        assert a[k][0] == pytest.approx(b[k][0], abs=1e-12)
    T1 = compose_grood_suntay(F, 20.0, 5.0, 5.0, 3.0, 4.0, -20.0, "right")
    a = grood_suntay(F, T1, "right")
    b = grood_suntay(F, T1, "right", translation="projected")
    assert a["tf_lateral_mm"][0] == pytest.approx(3.0, abs=1e-9)
    # projection of H = q1 e1 + q3 e3 on e1 is q1 + q3 e1.e3 with e1.e3 = sin(-5 deg) for a right knee
    assert b["tf_lateral_mm"][0] == pytest.approx(3.0 + (-20.0) * np.sin(np.radians(-5.0)), abs=1e-9)
    t = grood_suntay(F, T1, "right", translation="tibial")
    assert t["tf_superior_mm"][0] == pytest.approx(np.linalg.solve(T1[0], np.r_[0, 0, 0, 1.0])[1] * -1, abs=1e-9)


def test_bad_input_errors():
    with pytest.raises(KneeprepError, match="side"):
        grood_suntay(np.eye(4), np.eye(4), "up")
    bad = np.eye(4)
    bad[0, 0] = 2.0
    with pytest.raises(KneeprepError, match="T_tib: frame 0 is not a rigid"):
        grood_suntay(np.eye(4), bad, "right")
    with pytest.raises(KneeprepError, match="frames"):
        grood_suntay(np.tile(np.eye(4), (3, 1, 1)), np.tile(np.eye(4), (2, 1, 1)), "right")
    with pytest.raises(KneeprepError, match="translation"):
        grood_suntay(np.eye(4), np.eye(4), "right", translation="clinical")


def test_nan_frames_pass_through():
    T = np.tile(np.eye(4), (3, 1, 1))
    T[1] = np.nan
    out = grood_suntay(np.eye(4), T, "right")
    assert np.isnan(out["tf_flexion_deg"][1]) and out["tf_flexion_deg"][0] == 0.0


_OPENSIM_SCRIPT = r'''
import json, os, sys
import numpy as np
import opensim as osim
rng = np.random.default_rng(int(sys.argv[1]))
out, alive = [], []   # keep every SWIG object alive until os._exit (their destructors crash in any order)
for k in range(int(sys.argv[2])):
    m = osim.Model()
    fem = osim.Body("femur", 1.0, osim.Vec3(0), osim.Inertia(0.1, 0.1, 0.1))
    tib = osim.Body("tibia", 1.0, osim.Vec3(0), osim.Inertia(0.1, 0.1, 0.1))
    m.addBody(fem); m.addBody(tib)
    o, r = rng.normal(0, 50, 3), rng.uniform(-3, 3, 3)
    m.addJoint(osim.WeldJoint("weld", m.getGround(), osim.Vec3(*o), osim.Vec3(*r), fem, osim.Vec3(0), osim.Vec3(0)))
    st, keep = osim.SpatialTransform(), []
    names = ["flex", "add", "rot", "tx", "ty", "tz"]
    # the lenhart2015 knee_r CustomJoint: rotations about z, x, y then translations along the parent x, y, z
    for i, (ax, nm) in enumerate(zip([(0, 0, 1), (1, 0, 0), (0, 1, 0), (1, 0, 0), (0, 1, 0), (0, 0, 1)], names)):
        ta, arr, f = st.getTransformAxis(i), osim.ArrayStr(), osim.LinearFunction(1.0, 0.0)
        arr.append(nm); keep.append((arr, f))
        ta.setCoordinateNames(arr); ta.setAxis(osim.Vec3(*ax)); ta.setFunction(f)
    cj = osim.CustomJoint("knee", fem, tib, st)
    m.addJoint(cj)
    s = m.initSystem()
    alive.append((m, fem, tib, st, keep, cj, s))
    q = list(np.r_[np.radians([rng.uniform(-10, 120), rng.uniform(-20, 20), rng.uniform(-40, 40)]), rng.normal(0, 10, 3)])
    for nm, v in zip(names, q):
        m.getCoordinateSet().get(nm).setValue(s, float(v), False)
    m.realizePosition(s)
    def T(b):
        X = b.getTransformInGround(s)
        M = np.eye(4)
        for i in range(3):
            for j in range(3):
                M[i, j] = X.R().get(i, j)
            M[i, 3] = X.p().get(i)
        return M.tolist()
    out.append({"q": q, "femur": T(fem), "tibia": T(tib)})
sys.stdout.write(json.dumps(out)); sys.stdout.flush()
os._exit(0)   # skip interpreter teardown: the SWIG objects crash when garbage-collected in this order
'''


def test_against_opensim_customjoint(tmp_path):
    """Third implementation: OpenSim/Simbody's CustomJoint (as lenhart2015's knee_r: z, x, y rotations, translations
    along the femoral axes) poses the tibia from six coordinates; our Grood-Suntay angles and 'femoral' translations
    must return them (right knee: flexion = -q_z, valgus = -q_x, external = -q_y)."""
    import importlib.util
    import json
    import subprocess
    import sys
    if importlib.util.find_spec("opensim") is None:
        pytest.skip("opensim not installed (pip install opensim; test extra)")
    script = tmp_path / "osim_poses.py"
    script.write_text(_OPENSIM_SCRIPT)
    run = subprocess.run([sys.executable, str(script), "4", "25"], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr[-2000:]
    data = json.loads(run.stdout)
    Tf = np.array([d["femur"] for d in data])
    Tt = np.array([d["tibia"] for d in data])
    q = np.array([d["q"] for d in data])
    out = grood_suntay(Tf, Tt, "right", translation="femoral")
    np.testing.assert_allclose(out["tf_flexion_deg"], -np.degrees(q[:, 0]), atol=1e-9)
    np.testing.assert_allclose(out["tf_valgus_deg"], -np.degrees(q[:, 1]), atol=1e-9)
    np.testing.assert_allclose(out["tf_external_deg"], -np.degrees(q[:, 2]), atol=1e-9)
    np.testing.assert_allclose(out["tf_anterior_mm"], q[:, 3], atol=1e-9)
    np.testing.assert_allclose(out["tf_superior_mm"], q[:, 4], atol=1e-9)
    np.testing.assert_allclose(out["tf_lateral_mm"], q[:, 5], atol=1e-9)
    # a left knee posed by the same joint (OpenSim keeps z to the right for both legs): mirrored signs
    left = grood_suntay(Tf, Tt, "left", translation="femoral")
    np.testing.assert_allclose(left["tf_flexion_deg"], -np.degrees(q[:, 0]), atol=1e-9)
    np.testing.assert_allclose(left["tf_valgus_deg"], np.degrees(q[:, 1]), atol=1e-9)
    np.testing.assert_allclose(left["tf_external_deg"], np.degrees(q[:, 2]), atol=1e-9)
    np.testing.assert_allclose(left["tf_lateral_mm"], -q[:, 5], atol=1e-9)
    # the converter of OpenSim-JAM coordinates (lenhart2015 sign: rotation angle = -knee_flex_r) gives the same
    # table as Grood-Suntay on OpenSim's own poses, in every translation convention
    from kneeprep.post.trials import opensim_coordinates_table
    coords = {"time_s": np.arange(len(q), dtype=float), "knee_flex_r_deg": -np.degrees(q[:, 0]),
              "knee_add_r_deg": np.degrees(q[:, 1]), "knee_rot_r_deg": np.degrees(q[:, 2]),
              "knee_tx_r_mm": q[:, 3], "knee_ty_r_mm": q[:, 4], "knee_tz_r_mm": q[:, 5]}
    for conv in ("floating", "projected", "tibial", "femoral"):
        a = opensim_coordinates_table(coords, "right", translation=conv)
        b = grood_suntay(Tf, Tt, "right", translation=conv)
        for k in b:
            np.testing.assert_allclose(a[k], b[k], atol=1e-9, err_msg=f"{conv} {k}")

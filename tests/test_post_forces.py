"""forces.py: torque signs are work-conjugate to the kinematics, femur loads, contact side fallback."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation as Rot

from kneeprep.model.model import ContactPair, Load, Model, RigidBody
from kneeprep.model.results import Results
from kneeprep.post import forces
from kneeprep.post.kinematics import compose_grood_suntay

SIDES = ("right", "left")


def _two_body_model(loads, contacts=()):
    bodies = [RigidBody("femur", 1.0, np.zeros(3), np.eye(3), fixed=True), RigidBody("tibia", 1.0, np.zeros(3), np.eye(3))]
    return Model("m", bodies=bodies, loads=list(loads), contacts=list(contacts))


def _results(n, load_names=(), load_values=None, contact_names=(), cf=None, cop=None, poses=None):
    P = np.tile(np.eye(4), (n, 2, 1, 1)) if poses is None else poses
    return Results(time=np.arange(n, dtype=float), step=np.zeros(n, int), step_names=["s"], body_names=["femur", "tibia"],
                   body_poses=P, load_names=list(load_names), load_values=load_values, contact_names=list(contact_names),
                   contact_force=cf, contact_cop=cop)


@pytest.mark.parametrize("side", SIDES)
def test_torque_columns_do_positive_work_on_their_rotation(side):
    """A torque whose applied_<dof>_Nm is positive must do positive work on a small increase of that Grood-Suntay
    angle: M . rotvec(dR) > 0 (independent check of the signs of flexion, valgus, external)."""
    rng = np.random.default_rng(5)
    Tf = np.eye(4)
    Tf[:3, :3] = Rot.random(random_state=3).as_matrix()
    for _ in range(10):
        gs = [rng.uniform(0, 60), rng.uniform(-8, 8), rng.uniform(-15, 15), 0.0, 0.0, 0.0]
        T0 = compose_grood_suntay(Tf, *gs, side)
        for j, col in ((0, "applied_flexion_Nm"), (1, "applied_valgus_Nm"), (2, "applied_external_Nm")):
            g1 = list(gs)
            g1[j] += 1e-4
            T1 = compose_grood_suntay(Tf, *g1, side)
            w = Rot.from_matrix(T1[0, :3, :3] @ T0[0, :3, :3].T).as_rotvec()
            w /= np.linalg.norm(w)
            # a pure torque along w (N mm) on the tibia
            model = _two_body_model([Load("t", "torque", "tibia", vector=w * 1000.0)])
            res = _results(1, ["t"], np.ones((1, 1)))
            out = forces.applied_loads(model, res, np.asarray(Tf)[None], T0, side)
            assert out[col][0] > 0.99, (col, out)
            # the same torque on the femur acts the opposite way on the relative motion
            model = _two_body_model([Load("t", "torque", "femur", vector=w * 1000.0)])
            assert forces.applied_loads(model, res, np.asarray(Tf)[None], T0, side)[col][0] < -0.99


def test_force_in_body_frame_rotates_with_body():
    """A force given in the tibia's reference orientation follows the tibia's rotation."""
    R = Rot.from_rotvec([0, 0, -np.pi / 2]).as_matrix()     # tibia rotated 90 deg about -z
    P = np.tile(np.eye(4), (1, 2, 1, 1))
    P[0, 1, :3, :3] = R
    T_tib = P[:, 1] @ np.eye(4)
    for frame, expect in (("tibia", 50.0), ("global", None)):
        model = _two_body_model([Load("f", "force", "tibia", vector=np.array([1.0, 0, 0]), frame=frame)])
        out = forces.applied_loads(model, _results(1, ["f"], np.full((1, 1), 50.0), poses=P), np.eye(4)[None], T_tib,
                                   "right")
        if expect is not None:
            assert out["applied_anterior_N"][0] == pytest.approx(50.0)
        else:   # a global +x force seen in the rotated tibial frame: R^T x = (0, 1, 0) -> superior
            assert out["applied_superior_N"][0] == pytest.approx(50.0)
            assert out["applied_anterior_N"][0] == pytest.approx(0.0, abs=1e-12)


def test_contact_without_compartment_names_split_by_cop_side():
    n = 4
    pair = ContactPair("tf", ("femur", "cartilage"), ("tibia", "plateau"))
    cf = np.zeros((n, 1, 3))
    cf[:, 0, 1] = -100.0                                           # femur pushes tibia distally
    cop = np.zeros((n, 1, 3))
    cop[:, 0, 2] = [-20.0, -5.0, 10.0, 25.0]                       # z = right = lateral for a right knee
    res = _results(n, contact_names=["tf"], cf=cf, cop=cop)
    model = _two_body_model([], [pair])
    T = np.tile(np.eye(4), (n, 1, 1))
    out = forces.contact_summary(model, res, T, "right")
    np.testing.assert_allclose(out["tf_medial_contact_N"], [100, 100, 0, 0])
    np.testing.assert_allclose(out["tf_lateral_contact_N"], [0, 0, 100, 100])
    np.testing.assert_allclose(out["tf_medial_contact_superior_N"], [100, 100, 0, 0])
    assert np.isnan(out["tf_lateral_cop_lateral_mm"][:2]).all()
    np.testing.assert_allclose(out["tf_lateral_cop_lateral_mm"][2:], [10, 25])
    left = forces.contact_summary(model, res, T, "left")          # for a left knee +z is medial
    np.testing.assert_allclose(left["tf_lateral_contact_N"], [100, 100, 0, 0])
    np.testing.assert_allclose(left["tf_lateral_cop_lateral_mm"][:2], [20, 5])


def test_column_name_and_errors():
    assert forces.column_name("deep MCL (ant)") == "deep_MCL_ant"
    from kneeprep.errors import KneeprepError
    with pytest.raises(KneeprepError):
        forces.column_name("--")
    model = _two_body_model([], [])
    res = _results(2, contact_names=["x"], cf=np.zeros((2, 1, 3)), cop=np.zeros((2, 1, 3)))
    with pytest.raises(KneeprepError, match="contact 'x' in the results is not in the model"):
        forces.contact_summary(model, res, np.tile(np.eye(4), (2, 1, 1)), "right")


def test_applied_load_zero_outside_its_steps():
    model = _two_body_model([Load("f", "force", "tibia", vector=np.array([1.0, 0, 0]), steps=["load"])])
    res = _results(4, ["f"], np.full((4, 1), 30.0))
    res.step_names = ["settle", "load"]
    res.step = np.array([0, 0, 1, 1])
    out = forces.applied_loads(model, res, np.tile(np.eye(4), (4, 1, 1)), np.tile(np.eye(4), (4, 1, 1)), "right")
    np.testing.assert_allclose(out["applied_anterior_N"], [0, 0, 30, 30])

"""Anatomical frames from landmarks: axes, handedness, sides, errors."""
import numpy as np
import pytest

from kneeprep.errors import KneeprepError
from kneeprep.post import frames


def _is_rigid(T):
    R = T[:3, :3]
    return np.allclose(R.T @ R, np.eye(3), atol=1e-12) and np.isclose(np.linalg.det(R), 1.0)


def test_femur_right_axes():
    # model frame of a right knee: x anterior, y superior, z lateral; epicondylar axis tilted 3 deg
    me, le = np.array([1.0, -2.0, -40.0]), np.array([-1.0, 2.0, 40.0])
    T = frames.femur_frame(me, le, "right", hip_centre=[10.0, 420.0, 5.0], anterior_point=[30.0, 0, 0])
    assert _is_rigid(T)
    np.testing.assert_allclose(T[:3, 3], [0, 0, 0], atol=1e-12)
    y = np.array([10.0, 420.0, 5.0]) / np.linalg.norm([10.0, 420.0, 5.0])
    np.testing.assert_allclose(T[:3, 1], y, atol=1e-12)          # long axis kept exactly (primary="long")
    assert T[2, 2] > 0.99 and T[0, 0] > 0.99                     # z lateral (= right), x anterior
    Tml = frames.femur_frame(me, le, "right", hip_centre=[10.0, 420.0, 5.0], primary="ml")
    np.testing.assert_allclose(Tml[:3, 2], (le - me) / np.linalg.norm(le - me), atol=1e-12)


def test_left_frames_are_sagittal_mirrors():
    """Mirroring the landmarks of a right knee (z -> -z) and calling side='left' gives the mirrored frame:
    same x and y, z still pointing right (now medial), right handed."""
    M = np.diag([1.0, 1.0, -1.0])
    me, le, hip = np.array([2.0, -1.0, -38.0]), np.array([-3.0, 1.0, 41.0]), np.array([15.0, 400.0, 8.0])
    Tr = frames.femur_frame(me, le, "right", hip_centre=hip)
    Tl = frames.femur_frame(M @ me, M @ le, "left", hip_centre=M @ hip, anterior_point=[40.0, 0, 0])
    assert _is_rigid(Tl)
    np.testing.assert_allclose(Tl[:3, 0], M @ Tr[:3, 0], atol=1e-12)
    np.testing.assert_allclose(Tl[:3, 1], M @ Tr[:3, 1], atol=1e-12)
    np.testing.assert_allclose(Tl[:3, 2], -(M @ Tr[:3, 2]), atol=1e-12)   # still points to the right
    assert Tl[2, 2] > 0.99


def test_tibia_from_plateau_or_malleoli():
    kw = dict(medial_plateau=[0, 0, -25.0], lateral_plateau=[0, 0, 25.0], medial_malleolus=[0, -380, -30.0],
              lateral_malleolus=[4, -380, 30.0])
    T = frames.tibia_frame("right", **kw)
    assert _is_rigid(T)
    np.testing.assert_allclose(T[:3, 1], np.array([-2.0, 380, 0]) / np.hypot(2.0, 380), atol=1e-12)
    T2 = frames.tibia_frame("right", knee_centre=[0, 0, 0], medial_malleolus=kw["medial_malleolus"],
                            lateral_malleolus=kw["lateral_malleolus"], primary="ml")
    ml = np.array([4.0, 0, 60.0]) / np.linalg.norm([4.0, 0, 60.0])
    np.testing.assert_allclose(T2[:3, 2], ml, atol=1e-12)
    T3 = frames.tibia_frame("right", medial_plateau=[0, 0, -25.0], lateral_plateau=[0, 0, 25.0],
                            ankle_centre=[0, -380, 0])
    np.testing.assert_allclose(T3, np.eye(4), atol=1e-12)


def test_patella_frame():
    T = frames.patella_frame(superior=[40, 20, 0], inferior=[40, -20, 0], medial=[38, 0, -20], lateral=[38, 0, 22],
                             side="right", anterior_point=[60, 0, 0])
    assert _is_rigid(T)
    np.testing.assert_allclose(T[:3, 3], [39, 0, 0.5], atol=1e-12)
    assert T[0, 0] > 0.99 and T[1, 1] > 0.99


def test_errors_name_the_problem():
    with pytest.raises(KneeprepError, match="epicondyles"):
        frames.femur_frame([0, 0, 1.0], [0, 0, 1.0], "right", hip_centre=[0, 400, 0])
    with pytest.raises(KneeprepError, match="hip_centre or shaft_point"):
        frames.femur_frame([0, 0, -1.0], [0, 0, 1.0], "right")
    with pytest.raises(KneeprepError, match="nearly parallel"):
        frames.femur_frame([0, 0, -40.0], [0, 0, 40.0], "right", hip_centre=[0, 0, 400.0])
    with pytest.raises(KneeprepError, match="not describe a left knee"):
        frames.femur_frame([0, 0, -40.0], [0, 0, 40.0], "left", hip_centre=[0, 400, 0], anterior_point=[30, 0, 0])
    with pytest.raises(KneeprepError, match="lateral_epicondyle"):
        frames.femur_frame([0, 0, -40.0], [0, np.nan, 40.0], "right", hip_centre=[0, 400, 0])
    with pytest.raises(KneeprepError, match="ankle_centre or medial_malleolus"):
        frames.tibia_frame("right", medial_plateau=[0, 0, -1.0], lateral_plateau=[0, 0, 1.0])
    with pytest.raises(KneeprepError, match="side"):
        frames.check_side("middle")


def test_frames_in_global():
    A = frames.tibia_frame("right", medial_plateau=[0, 0, -25.0], lateral_plateau=[0, 0, 25.0],
                           ankle_centre=[0, -380, 0])
    A[:3, 3] = [1.0, 2.0, 3.0]
    P = np.tile(np.eye(4), (2, 1, 1))
    P[1, :3, 3] = [10.0, 0, 0]
    G = frames.frames_in_global(P, A)
    np.testing.assert_allclose(G[1, :3, 3], [11.0, 2.0, 3.0])
    with pytest.raises(KneeprepError, match="body_poses"):
        frames.frames_in_global(np.ones((2, 4, 4)), A)


def test_frames_from_landmarks():
    lm = {"medial_epicondyle": [0, 0, -40.0], "lateral_epicondyle": [0, 0, 40.0], "hip_centre": [0, 420.0, 0],
          "medial_plateau": [0, -10, -25.0], "lateral_plateau": [0, -10, 25.0], "ankle_centre": [0, -400, 0.0],
          "patella_superior": [40, 20, 0], "patella_inferior": [40, -20, 0], "patella_medial": [38, 0, -20],
          "patella_lateral": [38, 0, 20]}
    fr = frames.frames_from_landmarks(lm, "right")
    np.testing.assert_allclose(fr["femur"], np.eye(4), atol=1e-12)
    np.testing.assert_allclose(fr["tibia"][:3, :3], np.eye(3), atol=1e-12)
    np.testing.assert_allclose(fr["patella"][:3, 3], [39, 0, 0], atol=1e-12)
    assert set(frames.frames_from_landmarks({"medial_epicondyle": [0, 0, -1], "lateral_epicondyle": [0, 0, 1],
                                             "femoral_shaft": [0, 200, 0]}, "left")) == {"femur"}
    with pytest.raises(KneeprepError, match="need medial_epicondyle"):
        frames.frames_from_landmarks({"medial_epicondyle": [0, 0, -1]}, "right")
    with pytest.raises(KneeprepError, match="ankle_centre or medial_malleolus"):
        frames.frames_from_landmarks({"medial_plateau": [0, 0, -1], "lateral_plateau": [0, 0, 1]}, "right")


def test_frames_in_global_tolerates_integrator_drift_only():
    from scipy.spatial.transform import Rotation as Rot
    P = np.tile(np.eye(4), (2, 1, 1))
    P[:, :3, :3] = Rot.from_rotvec([[0.1, 0.2, 0.3], [0.0, 0.5, 0.0]]).as_matrix()
    drift = P.copy()
    drift[:, :3, :3] *= 1 + 2e-6                      # round-off size: projected back onto a rotation
    G = frames.frames_in_global(drift, np.eye(4))
    np.testing.assert_allclose(G, P, atol=1e-9)
    bad = P.copy()
    bad[1, :3, :3] *= 1.01
    with pytest.raises(KneeprepError, match="body_poses: frame 1 is not a rigid"):
        frames.frames_in_global(bad, np.eye(4))

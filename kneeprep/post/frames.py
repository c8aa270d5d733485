"""Anatomical coordinate systems of the femur, tibia and patella.

Convention (used by every function in kneeprep.post and by
``RigidBody.anatomical_frame``): a frame is a 4x4 homogeneous matrix whose
columns 0, 1, 2 are the unit axes and column 3 the origin, all in the frame
of the points given (normally the model frame, mm):

* x: anterior
* y: superior (proximal; along the bone's long axis)
* z: to the subject's RIGHT, i.e. lateral for a right knee and medial for a
  left knee.

The axes are right handed for both sides (x cross y = z), as in the ISB
recommendation (Wu et al. 2002, J Biomech 35:543).  Left knees are therefore
not given mirrored (left-handed) frames; instead the kinematics module flips
the signs of the varus-valgus, internal-external and medial-lateral outputs
for ``side="left"`` so that the named positive direction (valgus, external,
lateral) means the same anatomical motion on both sides.

Construction: the *primary* axis is kept exactly (default: the long axis, as
ISB does for the femur and tibia), the second axis is made orthogonal to it
by Gram-Schmidt, and the third completes the right-handed set.
"""
from __future__ import annotations

from typing import Literal

import numpy as np

from kneeprep.errors import KneeprepError

Side = Literal["right", "left"]

_MIN_LEN = 1e-6      # mm: two landmarks closer than this are "coincident"
_MIN_SIN = 0.05      # sine of the smallest accepted angle between two axes (~3 deg)


def check_side(side: str) -> Side:
    """Return ``side`` normalised to "right"/"left"; raise KneeprepError otherwise."""
    s = str(side).strip().lower()
    if s in ("right", "r"):
        return "right"
    if s in ("left", "l"):
        return "left"
    raise KneeprepError(f"side must be 'right' or 'left', got {side!r}")


def _pt(p, name: str) -> np.ndarray:
    a = np.asarray(p, dtype=float)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise KneeprepError(f"landmark {name!r}: expected 3 finite coordinates (mm), got {p!r}")
    return a


def _unit(v: np.ndarray, what: str) -> np.ndarray:
    n = float(np.linalg.norm(v))
    if n < _MIN_LEN:
        raise KneeprepError(f"{what}: the two landmarks coincide (distance {n:.3g} mm)")
    return v / n


def frame_from_axes(origin, long_axis, right_axis, primary: Literal["long", "ml"] = "long") -> np.ndarray:
    """Right-handed anatomical frame from a long (superior) and a rightward axis.

    Parameters
    ----------
    origin : (3,) mm
    long_axis : (3,) direction pointing superior (any length > 0)
    right_axis : (3,) direction pointing to the subject's right
    primary : "long" keeps ``long_axis`` exactly and orthogonalises the
        right axis against it; "ml" keeps ``right_axis`` exactly.

    Returns
    -------
    (4, 4) frame; columns x (anterior), y (superior), z (right), origin.
    """
    o = _pt(origin, "origin")
    y = _unit(np.asarray(long_axis, float), "long axis")
    z = _unit(np.asarray(right_axis, float), "medial-lateral axis")
    s = np.linalg.norm(np.cross(y, z))
    if s < _MIN_SIN:
        raise KneeprepError(f"long axis and medial-lateral axis are nearly parallel (angle {np.degrees(np.arcsin(min(s, 1))):.2f} deg)")
    if primary == "long":
        z = _unit(z - (z @ y) * y, "medial-lateral axis")
    elif primary == "ml":
        y = _unit(y - (y @ z) * z, "long axis")
    else:
        raise KneeprepError(f"primary must be 'long' or 'ml', got {primary!r}")
    x = np.cross(y, z)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, o
    return T


def _right(medial: np.ndarray, lateral: np.ndarray, side: Side) -> np.ndarray:
    """Vector pointing to the subject's right from a medial and a lateral point."""
    return lateral - medial if side == "right" else medial - lateral


def _check_anterior(T: np.ndarray, anterior_point, bone: str, side: Side) -> None:
    if anterior_point is None:
        return
    a = _pt(anterior_point, f"{bone} anterior_point")
    if (a - T[:3, 3]) @ T[:3, 0] <= 0:
        raise KneeprepError(
            f"{bone} frame: the anterior check point lies posterior to the origin; the landmarks "
            f"do not describe a {side} knee (wrong side, or medial/lateral landmarks swapped)")


def femur_frame(medial_epicondyle, lateral_epicondyle, side: str, *, hip_centre=None, shaft_point=None,
                primary: Literal["long", "ml"] = "long", anterior_point=None) -> np.ndarray:
    """Femoral anatomical frame.

    Origin: midpoint of the epicondyles.  y: origin -> hip centre (mechanical
    axis, ISB) or origin -> a proximal shaft point.  z: epicondylar axis,
    pointing right.  x = y cross z (anterior).

    Parameters
    ----------
    medial_epicondyle, lateral_epicondyle : (3,) mm
    side : "right" or "left"
    hip_centre, shaft_point : (3,) mm; exactly one is used (hip centre first)
    primary : see :func:`frame_from_axes`
    anterior_point : optional (3,) point known to be anterior of the knee
        (e.g. on the patella or trochlea); raises if the frame disagrees, which
        catches a wrong ``side`` or swapped landmarks.

    Returns
    -------
    (4, 4) frame in the landmarks' frame.
    """
    side = check_side(side)
    me, le = _pt(medial_epicondyle, "medial_epicondyle"), _pt(lateral_epicondyle, "lateral_epicondyle")
    prox = hip_centre if hip_centre is not None else shaft_point
    if prox is None:
        raise KneeprepError("femur frame needs hip_centre or shaft_point")
    p = _pt(prox, "hip_centre" if hip_centre is not None else "shaft_point")
    o = 0.5 * (me + le)
    _unit(le - me, "femur epicondyles (medial_epicondyle, lateral_epicondyle)")
    T = frame_from_axes(o, p - o, _right(me, le, side), primary)
    _check_anterior(T, anterior_point, "femur", side)
    return T


def tibia_frame(side: str, *, medial_plateau=None, lateral_plateau=None, medial_malleolus=None,
                lateral_malleolus=None, ankle_centre=None, knee_centre=None,
                primary: Literal["long", "ml"] = "long", anterior_point=None) -> np.ndarray:
    """Tibial anatomical frame.

    Origin: midpoint of the medial and lateral plateau points, else
    ``knee_centre``.  y: distal point -> origin, the distal point being
    ``ankle_centre`` or the midpoint of the malleoli.  z: plateau points
    (medial -> lateral, pointing right), else the malleoli.

    Parameters
    ----------
    side : "right" or "left"
    medial_plateau, lateral_plateau, medial_malleolus, lateral_malleolus,
    ankle_centre, knee_centre : (3,) mm, optional (see above for which are
        needed)
    primary, anterior_point : see :func:`femur_frame`

    Returns
    -------
    (4, 4) frame.
    """
    side = check_side(side)
    have_plat = medial_plateau is not None and lateral_plateau is not None
    have_mall = medial_malleolus is not None and lateral_malleolus is not None
    if have_plat:
        mp, lp = _pt(medial_plateau, "medial_plateau"), _pt(lateral_plateau, "lateral_plateau")
        o = 0.5 * (mp + lp)
    elif knee_centre is not None:
        o = _pt(knee_centre, "knee_centre")
    else:
        raise KneeprepError("tibia frame needs medial_plateau + lateral_plateau, or knee_centre")
    if ankle_centre is not None:
        d = _pt(ankle_centre, "ankle_centre")
    elif have_mall:
        mm, lm = _pt(medial_malleolus, "medial_malleolus"), _pt(lateral_malleolus, "lateral_malleolus")
        d = 0.5 * (mm + lm)
    else:
        raise KneeprepError("tibia frame needs ankle_centre or medial_malleolus + lateral_malleolus")
    if have_plat:
        ml = _right(mp, lp, side)
        _unit(ml, "tibial plateau points (medial_plateau, lateral_plateau)")
    elif have_mall:
        ml = _right(mm, lm, side)
        _unit(ml, "malleoli (medial_malleolus, lateral_malleolus)")
    else:
        raise KneeprepError("tibia frame needs a medial-lateral pair: plateau points or malleoli")
    T = frame_from_axes(o, o - d, ml, primary)
    _check_anterior(T, anterior_point, "tibia", side)
    return T


def patella_frame(superior, inferior, medial, lateral, side: str, *, primary: Literal["long", "ml"] = "long",
                  anterior_point=None) -> np.ndarray:
    """Patellar anatomical frame.

    Origin: centroid of the four points.  y: inferior pole -> superior pole.
    z: medial -> lateral border, pointing right.  x = y cross z (anterior,
    away from the femur).

    Parameters
    ----------
    superior, inferior, medial, lateral : (3,) mm
    side, primary, anterior_point : see :func:`femur_frame`

    Returns
    -------
    (4, 4) frame.
    """
    side = check_side(side)
    s, i = _pt(superior, "superior"), _pt(inferior, "inferior")
    m, lat = _pt(medial, "medial"), _pt(lateral, "lateral")
    o = 0.25 * (s + i + m + lat)
    _unit(s - i, "patella poles (superior, inferior)")
    _unit(lat - m, "patella borders (medial, lateral)")
    T = frame_from_axes(o, s - i, _right(m, lat, side), primary)
    _check_anterior(T, anterior_point, "patella", side)
    return T


def check_frame(T, name: str = "frame", tol: float = 1e-6) -> np.ndarray:
    """Validate a (4, 4) or (n, 4, 4) rigid frame stack; return it as float (n, 4, 4).

    Raises KneeprepError naming ``name`` and the first bad index if a rotation
    block is not orthonormal with determinant +1 (to ``tol``) or the last row
    is not [0, 0, 0, 1].  Frames that are entirely NaN are allowed (missing
    measurement) and passed through.
    """
    A = np.asarray(T, dtype=float)
    if A.shape == (4, 4):
        A = A[None]
    if A.ndim != 3 or A.shape[1:] != (4, 4):
        raise KneeprepError(f"{name}: expected shape (4, 4) or (n, 4, 4), got {np.shape(T)}")
    ok = np.all(np.isfinite(A), axis=(1, 2))
    allnan = np.all(np.isnan(A.reshape(len(A), -1)), axis=1)
    bad = ~ok & ~allnan
    if bad.any():
        raise KneeprepError(f"{name}: frame {int(np.flatnonzero(bad)[0])} has non-finite entries")
    R = A[ok, :3, :3]
    if len(R):
        err = np.linalg.norm(np.einsum("nji,njk->nik", R, R) - np.eye(3), axis=(1, 2))
        det = np.linalg.det(R)
        row = np.abs(A[ok, 3] - np.array([0, 0, 0, 1.0])).max(axis=1)
        badr = (err > tol) | (np.abs(det - 1) > tol) | (row > tol)
        if badr.any():
            k = int(np.flatnonzero(ok)[np.flatnonzero(badr)[0]])
            raise KneeprepError(f"{name}: frame {k} is not a rigid transform (|R^T R - I| = {err[badr][0]:.3g}, "
                                f"det = {det[badr][0]:.6g})")
    return A


def frames_in_global(body_poses: np.ndarray, anatomical_frame: np.ndarray) -> np.ndarray:
    """Anatomical frame of a body at each output frame.

    Parameters
    ----------
    body_poses : (n, 4, 4) reference -> current transforms of the body
        (``Results.body_poses[:, i]``)
    anatomical_frame : (4, 4) the body's anatomical frame in the model frame
        at the reference pose (``RigidBody.anatomical_frame``)

    Returns
    -------
    (n, 4, 4) anatomical frame in the model frame at each output frame.
    """
    P = np.array(body_poses, dtype=float, copy=True)
    if P.ndim == 3 and P.shape[1:] == (4, 4):
        # integrators accumulate round-off in the rotation blocks: project onto the nearest rotation when
        # the drift is small (<= 1e-4), let check_frame reject anything worse
        R = P[:, :3, :3]
        ok = np.all(np.isfinite(R), axis=(1, 2))
        if ok.any():
            err = np.linalg.norm(np.einsum("nji,njk->nik", R[ok], R[ok]) - np.eye(3), axis=(1, 2))
            fix = np.flatnonzero(ok)[(err > 0) & (err <= 1e-4)]
            if len(fix):
                U, _, Vt = np.linalg.svd(R[fix])
                P[fix, :3, :3] = U @ Vt
    P = check_frame(P, "body_poses")
    A = check_frame(anatomical_frame, "anatomical_frame")[0]
    return P @ A


#: Landmark names looked up by :func:`frames_from_landmarks` (first found wins for alternatives).
LANDMARK_NAMES = {
    "femur": {"medial_epicondyle": ("medial_epicondyle", "femur_medial_epicondyle"),
              "lateral_epicondyle": ("lateral_epicondyle", "femur_lateral_epicondyle"),
              "hip_centre": ("hip_centre", "hip_center", "femoral_head_centre", "femoral_head_center"),
              "shaft_point": ("femoral_shaft", "femur_shaft", "femoral_shaft_point")},
    "tibia": {"medial_plateau": ("medial_plateau", "tibia_medial_plateau"),
              "lateral_plateau": ("lateral_plateau", "tibia_lateral_plateau"),
              "medial_malleolus": ("medial_malleolus",), "lateral_malleolus": ("lateral_malleolus",),
              "ankle_centre": ("ankle_centre", "ankle_center", "tibial_shaft", "tibia_shaft", "tibial_shaft_point"),
              "knee_centre": ("knee_centre", "knee_center", "tibial_knee_centre")},
    "patella": {"superior": ("patella_superior", "patella_superior_pole"),
                "inferior": ("patella_inferior", "patella_inferior_pole"),
                "medial": ("patella_medial", "patella_medial_border"),
                "lateral": ("patella_lateral", "patella_lateral_border")},
}


def frames_from_landmarks(landmarks, side: str, primary: Literal["long", "ml"] = "long") -> dict[str, np.ndarray]:
    """Anatomical frames of every bone whose landmarks are present.

    Parameters
    ----------
    landmarks : mapping name -> (3,) mm, or an object with a ``points`` mapping
        (kneeprep.model.landmarks.Landmarks), in the model frame.  Names: see
        :data:`LANDMARK_NAMES` (e.g. medial_epicondyle, lateral_epicondyle,
        hip_centre or femoral_shaft; medial/lateral_plateau, medial/lateral_
        malleolus or ankle_centre; patella_superior/inferior/medial/lateral).
        A "tibial_shaft" point stands in for the ankle centre (a distal point
        on the tibial long axis).
    side : "right" or "left"

    Returns
    -------
    dict bone -> (4, 4) frame for "femur", "tibia", "patella" (only those with
    enough landmarks; a bone with some but not enough raises).
    """
    side = check_side(side)
    pts = getattr(landmarks, "points", landmarks)

    def find(bone):
        got = {}
        for arg, names in LANDMARK_NAMES[bone].items():
            for n in names:
                if n in pts:
                    got[arg] = pts[n]
                    break
        return got

    out = {}
    f = find("femur")
    if f:
        if not {"medial_epicondyle", "lateral_epicondyle"} <= set(f) or not ({"hip_centre", "shaft_point"} & set(f)):
            raise KneeprepError(f"femur frame: landmarks found {sorted(f)}; need medial_epicondyle, "
                                f"lateral_epicondyle and hip_centre or femoral_shaft")
        out["femur"] = femur_frame(f["medial_epicondyle"], f["lateral_epicondyle"], side, hip_centre=f.get("hip_centre"),
                                   shaft_point=f.get("shaft_point"), primary=primary)
    t = find("tibia")
    if t:
        out["tibia"] = tibia_frame(side, primary=primary, **t)
    p = find("patella")
    if p:
        if len(p) < 4:
            raise KneeprepError(f"patella frame: landmarks found {sorted(p)}; need patella_superior, "
                                f"patella_inferior, patella_medial, patella_lateral")
        out["patella"] = patella_frame(p["superior"], p["inferior"], p["medial"], p["lateral"], side, primary=primary)
    return out

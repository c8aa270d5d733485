"""Grood-Suntay joint coordinate systems of the tibiofemoral and patellofemoral joints.

Definitions (Grood & Suntay 1983, J Biomech Eng 105:136), with the frame
convention of :mod:`kneeprep.post.frames` (x anterior, y superior, z to the
subject's right, right handed on both sides):

* e1 = femoral z axis (the fixed medial-lateral flexion axis of the femur)
* e3 = distal body's y axis (tibial long axis; patellar inferior->superior axis)
* e2 = e3 x e1 / |e3 x e1|, the floating axis (points anterior)

Rotations (distal body relative to the femur):

* a: flexion angle about e1, from the femoral x axis to e2
  (``a = atan2(e2 . y_f, e2 . x_f)``);  flexion = -a (a positive rotation
  about the rightward axis turns anterior towards superior, i.e. extension)
* b: angle between e1 and e3 measured as ``b = atan2(e1 . e3, |e1 x e3|)``;
  positive b tilts the tibia's proximal end to the right.  valgus = -b for a
  right knee, +b for a left knee
* c: rotation about e3 from e2 to the distal body's x axis
  (``c = atan2(e2 . z_d, e2 . x_d)``); external = -c right, +c left

The same sequence gives the rotation ``R_f^T R_d = Rz(a) Rx(b) Ry(c)``
(intrinsic z-x-y), which the tests use as an independent derivation.

Translations of the vector H = O_d - O_f (femoral origin -> distal origin),
``translation=``:

* "floating" (default; Grood & Suntay's decomposition) H = q1 e1 + q2 e2 + q3 e3
  on the *non-orthogonal* basis: q2 = H . e2, and q1, q3 from the 2x2 system
  with k = e1 . e3 = sin(b).  lateral = q1 (right) or -q1 (left),
  anterior = q2, superior = q3.
* "projected": orthogonal projections H . e1, H . e2, H . e3 (what some
  software reports as "JCS translations"; differs from "floating" by terms of
  order sin(b) times the other component, e.g. 0.9 mm for 5 deg of valgus
  and 10 mm of axial offset).
* "tibial" (clinical axes of the distal bone): components of H in the distal
  body's own frame (x anterior, y superior, z right).
* "femoral": components of H in the femoral frame.

The choice of translation convention (and of the origins) is a known source
of disagreement between laboratories of several millimetres; record it with
the results (kinematics_table does so in its column metadata).

Patellofemoral: the same construction with the patella as distal body:
pf_flexion = -a, pf_lateral_spin (rotation about the floating AP axis, the
inferior pole moving laterally) = valgus-like sign, pf_lateral_tilt
(rotation about the patellar long axis with the anterior face turning
laterally) = external-like sign, pf_lateral/anterior/superior shifts as for
the tibia.
"""
from __future__ import annotations

import warnings
from typing import Literal

import numpy as np

from kneeprep.errors import KneeprepError
from kneeprep.post.frames import check_frame, check_side

Translation = Literal["floating", "projected", "tibial", "femoral"]
TRANSLATIONS = ("floating", "projected", "tibial", "femoral")

TF_COLUMNS = ("tf_flexion_deg", "tf_valgus_deg", "tf_external_deg", "tf_lateral_mm", "tf_anterior_mm", "tf_superior_mm")
PF_COLUMNS = ("pf_flexion_deg", "pf_lateral_spin_deg", "pf_lateral_tilt_deg", "pf_lateral_mm", "pf_anterior_mm",
              "pf_superior_mm")

_SINGULAR = 1e-8


def _jcs_raw(T_prox: np.ndarray, T_dist: np.ndarray, translation: str):
    """Raw GS quantities (radians, mm) with right-handed signs: a, b, c, t1, t2, t3."""
    if translation not in TRANSLATIONS:
        raise KneeprepError(f"translation must be one of {TRANSLATIONS}, got {translation!r}")
    xf, yf, zf, of = (T_prox[:, :3, i] for i in range(4))
    xd, yd, zd, od = (T_dist[:, :3, i] for i in range(4))
    e1, e3 = zf, yd
    c13 = np.cross(e3, e1)
    s = np.linalg.norm(c13, axis=1)                      # cos(b) >= 0
    singular = s < _SINGULAR
    with np.errstate(invalid="ignore", divide="ignore"):
        e2 = c13 / s[:, None]
    dot = lambda u, v: np.einsum("ni,ni->n", u, v)  # noqa: E731
    a = np.arctan2(dot(e2, yf), dot(e2, xf))
    k = dot(e1, e3)                                      # sin(b)
    b = np.arctan2(k, s)
    c = np.arctan2(dot(e2, zd), dot(e2, xd))
    H = od - of
    if translation == "floating":
        h1, h3 = dot(H, e1), dot(H, e3)
        with np.errstate(invalid="ignore", divide="ignore"):
            den = 1.0 - k * k
            q1 = (h1 - k * h3) / den
            q3 = (h3 - k * h1) / den
        t = (q1, dot(H, e2), q3)
    elif translation == "projected":
        t = (dot(H, e1), dot(H, e2), dot(H, e3))
    elif translation == "tibial":
        t = (dot(H, zd), dot(H, xd), dot(H, yd))
    else:
        t = (dot(H, zf), dot(H, xf), dot(H, yf))
    out = [a, b, c, *t]
    if singular.any():
        warnings.warn(f"Grood-Suntay singularity (long axis parallel to the flexion axis) at frames "
                      f"{np.flatnonzero(singular).tolist()}; their values are NaN", RuntimeWarning, stacklevel=3)
        for q in out:
            q[singular] = np.nan
    return out


def _prep(T_prox, T_dist, names):
    A = check_frame(T_prox, names[0])
    B = check_frame(T_dist, names[1])
    if len(A) == 1 and len(B) > 1:
        A = np.broadcast_to(A, B.shape)
    if len(B) == 1 and len(A) > 1:
        B = np.broadcast_to(B, A.shape)
    if A.shape != B.shape:
        raise KneeprepError(f"{names[0]} has {len(A)} frames but {names[1]} has {len(B)}")
    return A, B


def _signed(raw, side, cols):
    a, b, c, t1, t2, t3 = raw
    m = 1.0 if side == "left" else -1.0                  # sign for the side-dependent outputs
    l = -1.0 if side == "left" else 1.0                  # lateral sign
    vals = (-np.degrees(a), m * np.degrees(b), m * np.degrees(c), l * t1, t2, t3)
    return {name: np.asarray(v, dtype=float) for name, v in zip(cols, vals)}


def grood_suntay(T_fem, T_tib, side: str, translation: Translation = "floating") -> dict[str, np.ndarray]:
    """Tibiofemoral Grood-Suntay kinematics (tibia relative to femur).

    Parameters
    ----------
    T_fem, T_tib : (n, 4, 4) or (4, 4) anatomical frames of femur and tibia in
        one global frame at each output frame (``frames_in_global``), mm.
        A single (4, 4) frame is broadcast against the other stack.
    side : "right" or "left"
    translation : "floating" (default, Grood-Suntay), "projected", "tibial" or
        "femoral"; see the module docstring.

    Returns
    -------
    dict of (n,) arrays: tf_flexion_deg, tf_valgus_deg, tf_external_deg (deg),
    tf_lateral_mm, tf_anterior_mm, tf_superior_mm (mm); positive in the named
    anatomical direction for both sides.  NaN where an input frame is NaN or
    at the singularity (|valgus| = 90 deg).
    """
    side = check_side(side)
    A, B = _prep(T_fem, T_tib, ("T_fem", "T_tib"))
    return _signed(_jcs_raw(A, B, translation), side, TF_COLUMNS)


def patellofemoral(T_fem, T_pat, side: str, translation: Translation = "floating") -> dict[str, np.ndarray]:
    """Patellofemoral kinematics (patella relative to femur), Grood-Suntay sequence.

    Parameters
    ----------
    T_fem, T_pat : (n, 4, 4) or (4, 4) anatomical frames of femur and patella.
    side, translation : as :func:`grood_suntay`.

    Returns
    -------
    dict of (n,) arrays: pf_flexion_deg (about the femoral medial-lateral
    axis), pf_lateral_spin_deg (about the floating antero-posterior axis,
    inferior pole lateral positive), pf_lateral_tilt_deg (about the patellar
    long axis, anterior face turning lateral positive), pf_lateral_mm,
    pf_anterior_mm, pf_superior_mm.
    """
    side = check_side(side)
    A, B = _prep(T_fem, T_pat, ("T_fem", "T_pat"))
    return _signed(_jcs_raw(A, B, translation), side, PF_COLUMNS)


def _axis_angle(axis: np.ndarray, ang: np.ndarray) -> np.ndarray:
    """(n, 3, 3) rotations by ang (n,) about unit axes (n, 3) (Rodrigues)."""
    kx = np.zeros((len(ang), 3, 3))
    kx[:, 0, 1], kx[:, 0, 2], kx[:, 1, 2] = -axis[:, 2], axis[:, 1], -axis[:, 0]
    kx[:, 1, 0], kx[:, 2, 0], kx[:, 2, 1] = axis[:, 2], -axis[:, 1], axis[:, 0]
    s, c = np.sin(ang)[:, None, None], np.cos(ang)[:, None, None]
    return np.eye(3) + s * kx + (1 - c) * kx @ kx


def compose_grood_suntay(T_fem, flexion_deg, valgus_deg, external_deg, lateral_mm, anterior_mm, superior_mm,
                         side: str) -> np.ndarray:
    """Inverse of :func:`grood_suntay` (floating translations): distal frames from GS coordinates.

    Rotates a copy of the femoral frame about its z axis (e1), then about the
    rotated x axis (the floating axis e2), then about the resulting y axis
    (e3), and places the origin at O_f + q1 e1 + q2 e2 + q3 e3.  Useful to
    build prescribed poses (laxity tests at a given flexion).

    Parameters
    ----------
    T_fem : (n, 4, 4) or (4, 4) femoral anatomical frames.
    flexion_deg ... superior_mm : scalars or (n,) arrays, anatomical signs as
        returned by :func:`grood_suntay`.
    side : "right" or "left"

    Returns
    -------
    (n, 4, 4) distal (tibial or patellar) anatomical frames.
    """
    side = check_side(side)
    args = np.broadcast_arrays(*(np.atleast_1d(np.asarray(v, float)) for v in
                                 (flexion_deg, valgus_deg, external_deg, lateral_mm, anterior_mm, superior_mm)))
    F = check_frame(T_fem, "T_fem")
    n = max(len(F), len(args[0]))
    F = np.broadcast_to(F, (n, 4, 4))
    fl, vv, ie, ml, ap, si = (np.broadcast_to(v, (n,)) for v in args)
    m = 1.0 if side == "left" else -1.0
    l = -1.0 if side == "left" else 1.0
    a, b, c = -np.radians(fl), m * np.radians(vv), m * np.radians(ie)
    q1 = l * ml
    R = F[:, :3, :3].copy()
    e1 = R[:, :, 2].copy()
    R = _axis_angle(e1, a) @ R
    e2 = R[:, :, 0].copy()
    R = _axis_angle(e2, b) @ R
    e3 = R[:, :, 1].copy()
    R = _axis_angle(e3, c) @ R
    out = np.tile(np.eye(4), (n, 1, 1))
    out[:, :3, :3] = R
    out[:, :3, 3] = F[:, :3, 3] + q1[:, None] * e1 + ap[:, None] * e2 + si[:, None] * e3
    return out


def kinematics_table(model, results, side=None, translation: Translation = "floating", names=None):
    """Kinematics table of a simulation; see :func:`kneeprep.post.tables.kinematics_table`."""
    from kneeprep.post.tables import kinematics_table as _kt
    return _kt(model, results, side, translation, names)

"""Measured and peer trials as kinematics tables (same columns and conventions as simulations).

* body-transformation trials: OpenSim ``.sto`` (metres) via
  :func:`kneeprep.post.tables.sto_kinematics`, or the CSV form used in
  sample_images (columns ``<body>_Tij``, translations ``<body>_T14_mm`` ...
  in mm, first column ``frame`` or ``time_s``)
* OpenSim-JAM joint coordinates (``knee_flex_r_deg ... knee_tz_r_mm``,
  ``pf_flex_r_deg ... pf_tz_r_mm``): the lenhart2015 knee_r / pf_r
  CustomJoints rotate about the femoral z (coefficient -1 on knee_flex_r),
  then x (knee_add_r), then y (knee_rot_r), and translate along the femoral
  x, y, z axes; the same Z-X-Y sequence as Grood-Suntay, so the angles map
  one to one (right knee: flexion = knee_flex_r, valgus = -knee_add_r,
  external = -knee_rot_r) while the translations are *femoral-frame*
  components, converted here to the requested convention.  Verified against
  OpenSim itself in tests/test_post_kinematics.py.
"""
from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from kneeprep.errors import KneeprepError
from kneeprep.post.frames import check_side
from kneeprep.post.kinematics import grood_suntay, patellofemoral
from kneeprep.post.tables import sto_kinematics


def _read_plain_csv(path: Path) -> tuple[list[str], np.ndarray]:
    lines = [ln for ln in path.read_text().splitlines() if ln.strip() and not ln.startswith("#")]
    if not lines:
        raise KneeprepError(f"{path}: empty file")
    rows = list(csv.reader(lines))
    hdr = [h.strip() for h in rows[0]]
    try:
        data = np.array([[float(v) for v in r] for r in rows[1:]], dtype=float)
    except ValueError as e:
        raise KneeprepError(f"{path}: non-numeric value ({e})") from None
    if data.ndim != 2 or data.shape[1] != len(hdr):
        raise KneeprepError(f"{path}: rows do not all have {len(hdr)} fields")
    return hdr, data


def read_transforms_csv(path) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Body transforms from a CSV (``<body>_T11`` ... ``<body>_T44``, translation columns may end in ``_mm``).

    Returns
    -------
    (time or frame (n,), {body: (n, 4, 4) mm}); rotations projected onto the
    nearest rotation (error > 1e-3 raises).
    """
    path = Path(path)
    if not path.is_file():
        raise KneeprepError(f"{path}: no such file")
    hdr, data = _read_plain_csv(path)
    col = {h[:-3] if h.endswith("_mm") else h: i for i, h in enumerate(hdr)}
    bodies = [h[:-4] for h in col if h.endswith("_T11")]
    if not bodies:
        raise KneeprepError(f"{path}: no '<body>_T11' columns")
    out = {}
    for b in bodies:
        try:
            idx = [col[f"{b}_T{r}{c}"] for r in range(1, 5) for c in range(1, 5)]
        except KeyError as e:
            raise KneeprepError(f"{path}: body {b!r} lacks column {e}") from None
        T = data[:, idx].reshape(-1, 4, 4).copy()
        R = T[:, :3, :3]
        err = np.linalg.norm(np.einsum("nji,njk->nik", R, R) - np.eye(3), axis=(1, 2))
        if np.any(err > 1e-3):
            i = int(np.argmax(err))
            raise KneeprepError(f"{path}: body {b!r} row {i + 1}: rotation not orthonormal (error {err[i]:.3g})")
        U, _, Vt = np.linalg.svd(R)
        T[:, :3, :3] = U @ Vt
        T[:, 3] = [0, 0, 0, 1.0]
        out[b] = T
    return data[:, 0].copy(), out


def transforms_kinematics(path, side: str = "right", femur: str = "femur_distal_r", tibia: str = "tibia_proximal_r",
                          patella: str | None = "patella_r", translation: str = "floating") -> dict[str, np.ndarray]:
    """Kinematics table of a body-transformation trial (.sto in metres, or .csv in mm)."""
    path = Path(path)
    if path.suffix.lower() == ".sto":
        return sto_kinematics(path, side, femur, tibia, patella, translation=translation)
    t, T = read_transforms_csv(path)
    for b in (femur, tibia):
        if b not in T:
            raise KneeprepError(f"{path}: no body {b!r}; bodies: {sorted(T)}")
    tab = {"time_s": t}
    tab.update(grood_suntay(T[femur], T[tibia], side, translation))
    if patella and patella in T:
        tab.update(patellofemoral(T[femur], T[patella], side, translation))
    return tab


def _zxy(a, b, c) -> np.ndarray:
    ca, sa, cb, sb, cc, sc = np.cos(a), np.sin(a), np.cos(b), np.sin(b), np.cos(c), np.sin(c)
    n = len(a)
    Rz = np.zeros((n, 3, 3)); Rx = np.zeros((n, 3, 3)); Ry = np.zeros((n, 3, 3))  # noqa: E702
    Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1], Rz[:, 2, 2] = ca, -sa, sa, ca, 1
    Rx[:, 0, 0], Rx[:, 1, 1], Rx[:, 1, 2], Rx[:, 2, 1], Rx[:, 2, 2] = 1, cb, -sb, sb, cb
    Ry[:, 0, 0], Ry[:, 0, 2], Ry[:, 1, 1], Ry[:, 2, 0], Ry[:, 2, 2] = cc, sc, 1, -sc, cc
    return Rz @ Rx @ Ry


def opensim_coordinates_table(source, side: str = "right", translation: str = "floating",
                              knee: str = "knee", pf: str = "pf") -> dict[str, np.ndarray]:
    """Kinematics table from OpenSim-JAM knee_r / pf_r coordinates (peer simulations, e.g. COMAK).

    Parameters
    ----------
    source : CSV path with ``time_s`` and ``<knee>_flex_<s>_deg``, ``_add_``,
        ``_rot_`` (deg), ``_tx_``, ``_ty_``, ``_tz_`` (mm) columns (and the
        same for ``<pf>``: flex, rot, tilt, tx, ty, tz), or a dict of arrays
    side : "right" or "left" (column suffix _r / _l)
    translation : output translation convention (see kinematics)

    Returns
    -------
    kinematics table (time_s, tf_*, and pf_* when the pf columns exist).
    """
    side = check_side(side)
    s = "r" if side == "right" else "l"
    if isinstance(source, (str, Path)):
        hdr, data = _read_plain_csv(Path(source))
        cols = {h: data[:, i] for i, h in enumerate(hdr)}
    else:
        cols = {k: np.asarray(v, float) for k, v in source.items()}
    if "time_s" not in cols:
        raise KneeprepError(f"{source if isinstance(source, (str, Path)) else 'coordinates'}: no time_s column")

    def joint(prefix, rots):
        names = [f"{prefix}_{q}_{s}_deg" for q in rots] + [f"{prefix}_{q}_{s}_mm" for q in ("tx", "ty", "tz")]
        missing = [n for n in names if n not in cols]
        if missing:
            return None, missing
        fl, b, c = (np.radians(cols[n]) for n in names[:3])
        T = np.tile(np.eye(4), (len(fl), 1, 1))
        T[:, :3, :3] = _zxy(-fl, b, c)                 # coefficient -1 on the flexion coordinate
        T[:, :3, 3] = np.c_[cols[names[3]], cols[names[4]], cols[names[5]]]
        return T, []

    Tk, miss = joint(knee, ("flex", "add", "rot"))
    if Tk is None:
        raise KneeprepError(f"{source if isinstance(source, (str, Path)) else 'coordinates'}: missing {miss}")
    tab = {"time_s": cols["time_s"]}
    # OpenSim models use x anterior, y up, z to the subject's right for both legs, as kneeprep's frames do
    tab.update(grood_suntay(np.eye(4), Tk, side, translation))
    Tp, _ = joint(pf, ("flex", "rot", "tilt"))
    if Tp is not None:
        tab.update(patellofemoral(np.eye(4), Tp, side, translation))
    return tab

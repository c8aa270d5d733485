"""Kinematics/forces tables: build from Model + Results, write/read CSV, read OpenSim .sto trials.

A table is a dict ``column name -> (n,) float array`` (insertion order =
column order).  Column names carry their unit as a suffix (``_s``, ``_deg``,
``_mm``, ``_N``, ``_Nm``, ...), see DESIGN.md "Results contract".  CSV files
start with optional ``# key: value`` metadata lines (side, translation
convention, source), then one header row, then one row per output frame.
"""
from __future__ import annotations

import csv
import io
import math
from pathlib import Path

import numpy as np

from kneeprep.errors import KneeprepError
from kneeprep.io_util import atomic_path
from kneeprep.post import forces as _forces
from kneeprep.post.frames import check_side, frames_in_global
from kneeprep.post.kinematics import PF_COLUMNS, TF_COLUMNS, grood_suntay, patellofemoral

KINEMATICS_COLUMNS = ("time_s",) + TF_COLUMNS
UNIT_SUFFIXES = {"s": "s", "deg": "deg", "mm": "mm", "N": "N", "Nm": "N m", "Nmm": "N mm", "mm2": "mm^2",
                 "MPa": "MPa", "pct": "%", "J": "J", "idx": "index"}


def unit_of(column: str) -> str:
    """Unit of a column from its suffix; raise KneeprepError if the name has none."""
    suf = column.rsplit("_", 1)[-1] if "_" in column else ""
    if suf not in UNIT_SUFFIXES:
        raise KneeprepError(f"column {column!r}: name must end with a unit suffix "
                            f"({', '.join('_' + s for s in UNIT_SUFFIXES)})")
    return UNIT_SUFFIXES[suf]


# ---------------------------------------------------------------- CSV ----
def _fmt(v: float) -> str:
    return "nan" if not math.isfinite(v) else repr(float(v))


def write_csv(path, table: dict[str, np.ndarray], meta: dict[str, str] | None = None) -> Path:
    """Write a table atomically as CSV (full float precision, ``nan`` for missing).

    Parameters
    ----------
    path : output file
    table : column -> (n,) array; every column the same length, names with
        unit suffixes
    meta : optional ``# key: value`` header lines (no newlines in values)

    Returns
    -------
    Path written.
    """
    cols = list(table)
    if not cols:
        raise KneeprepError(f"{path}: refusing to write an empty table")
    arrs = [np.asarray(table[c], dtype=float).reshape(-1) for c in cols]
    n = len(arrs[0])
    for c, a in zip(cols, arrs):
        unit_of(c)
        if len(a) != n:
            raise KneeprepError(f"{path}: column {c!r} has {len(a)} rows, {cols[0]!r} has {n}")
    buf = io.StringIO()
    for k, v in (meta or {}).items():
        if "\n" in str(v) or "\n" in str(k):
            raise KneeprepError(f"{path}: metadata {k!r} must be one line")
        buf.write(f"# {k}: {v}\n")
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for i in range(n):
        w.writerow([_fmt(a[i]) for a in arrs])
    path = Path(path)
    with atomic_path(path) as tmp:
        tmp.write_text(buf.getvalue())
    return path


def read_csv(path, required: tuple[str, ...] | None = KINEMATICS_COLUMNS, allow_nan: bool = False,
             return_meta: bool = False):
    """Read a kneeprep CSV table (simulated or measured) and validate it.

    Parameters
    ----------
    path : CSV file (``# key: value`` lines first are metadata)
    required : columns that must be present (default: time_s and the six
        tibiofemoral columns; None = no requirement).  If any pf_* column is
        present, all six must be.
    allow_nan : accept NaN in the required and pf_* columns (other columns,
        e.g. a centre of pressure without contact, may always be NaN)
    return_meta : also return the metadata dict

    Returns
    -------
    dict column -> (n,) float array (and the meta dict if asked).

    Raises
    ------
    KneeprepError naming the file and the column/row at fault: missing file,
    no header, duplicate, unknown-unit or missing columns, ragged or
    non-numeric rows, NaN frames, non-increasing time_s.
    """
    path = Path(path)
    if not path.is_file():
        raise KneeprepError(f"{path}: no such table")
    meta: dict[str, str] = {}
    lines = path.read_text().splitlines()
    k = 0
    while k < len(lines) and (lines[k].startswith("#") or not lines[k].strip()):
        if ":" in lines[k]:
            key, val = lines[k][1:].split(":", 1)
            meta[key.strip()] = val.strip()
        k += 1
    rows = list(csv.reader(lines[k:]))
    if not rows:
        raise KneeprepError(f"{path}: no header row")
    cols = [c.strip() for c in rows[0]]
    dup = sorted({c for c in cols if cols.count(c) > 1})
    if dup:
        raise KneeprepError(f"{path}: duplicate columns {dup}")
    for c in cols:
        try:
            unit_of(c)
        except KneeprepError as e:
            raise KneeprepError(f"{path}: {e}") from None
    missing = [c for c in (required or ()) if c not in cols]
    pf = [c for c in cols if c.startswith("pf_") and c in PF_COLUMNS]
    if pf and len(pf) != len(PF_COLUMNS):
        missing += [c for c in PF_COLUMNS if c not in cols]
    if missing:
        raise KneeprepError(f"{path}: missing column(s) {missing}; found {cols}")
    data = np.full((len(rows) - 1, len(cols)), np.nan)
    for i, r in enumerate(rows[1:]):
        if len(r) != len(cols):
            raise KneeprepError(f"{path}: data row {i + 1} has {len(r)} fields, header has {len(cols)}")
        for j, v in enumerate(r):
            try:
                data[i, j] = float(v)
            except ValueError:
                raise KneeprepError(f"{path}: data row {i + 1}, column {cols[j]!r}: {v!r} is not a number") from None
    table = {c: data[:, j].copy() for j, c in enumerate(cols)}
    if not allow_nan:
        for c in list(required or ()) + pf:
            bad = np.flatnonzero(~np.isfinite(table[c]))
            if len(bad):
                raise KneeprepError(f"{path}: column {c!r} is NaN/inf in {len(bad)} frame(s), data rows "
                                    f"{(bad + 1).tolist()[:10]}{' ...' if len(bad) > 10 else ''}")
    if "time_s" in table and len(table["time_s"]) > 1:
        t = table["time_s"]
        dt = np.diff(t)
        if np.any(dt[np.isfinite(dt)] <= 0):
            i = int(np.flatnonzero(dt <= 0)[0])
            raise KneeprepError(f"{path}: time_s must increase; data row {i + 2} has {t[i + 1]!r} after {t[i]!r}")
    return (table, meta) if return_meta else table


# ---------------------------------------------------------------- .sto ---
def read_sto_transforms(path, length_scale: float = 1000.0, ortho_tol: float = 1e-3):
    """Read an OpenSim body-transformation .sto (per body 16 columns ``<body>_T11`` ... ``_T44``).

    Parameters
    ----------
    path : .sto file (OpenSim storage, tab separated, header up to ``endheader``)
    length_scale : multiplies the translations (default metres -> mm)
    ortho_tol : rotation blocks are projected onto the nearest rotation
        (SVD); a block further than this (Frobenius norm of R^T R - I) from a
        rotation raises.  The lenhart2015 dynamic-MRI files deviate by ~1e-6.

    Returns
    -------
    (time (n,), {body: (n, 4, 4) body frame in ground, mm}).  ``time`` is the
    file's first column as is (in the dynamic-MRI trials it is the frame
    number 1..60, not seconds).
    """
    path = Path(path)
    if not path.is_file():
        raise KneeprepError(f"{path}: no such .sto file")
    lines = path.read_text().splitlines()
    try:
        e = next(i for i, ln in enumerate(lines) if ln.strip().lower() == "endheader")
    except StopIteration:
        raise KneeprepError(f"{path}: no 'endheader' line (not an OpenSim storage file)") from None
    if e + 1 >= len(lines):
        raise KneeprepError(f"{path}: no column header after endheader")
    hdr = lines[e + 1].split("\t")
    rows = [ln.split("\t") for ln in lines[e + 2:] if ln.strip()]
    try:
        data = np.array([[float(v) for v in r] for r in rows], dtype=float)
    except ValueError as err:
        raise KneeprepError(f"{path}: non-numeric value in the data ({err})") from None
    if data.ndim != 2 or data.shape[1] != len(hdr):
        raise KneeprepError(f"{path}: rows do not all have {len(hdr)} columns")
    bodies = []
    for h in hdr:
        if h.endswith("_T11"):
            bodies.append(h[:-4])
    if not bodies:
        raise KneeprepError(f"{path}: no '<body>_T11' columns (not a body-transformation file)")
    out = {}
    for b in bodies:
        try:
            idx = [hdr.index(f"{b}_T{r}{c}") for r in range(1, 5) for c in range(1, 5)]
        except ValueError:
            raise KneeprepError(f"{path}: body {b!r} lacks some of its 16 _Tij columns") from None
        T = data[:, idx].reshape(-1, 4, 4).copy()
        R = T[:, :3, :3]
        err = np.linalg.norm(np.einsum("nji,njk->nik", R, R) - np.eye(3), axis=(1, 2))
        if np.any(err > ortho_tol) or np.any(np.linalg.det(R) <= 0):
            i = int(np.argmax(err))
            raise KneeprepError(f"{path}: body {b!r} frame {i}: rotation is not orthonormal (error {err[i]:.3g})")
        U, _, Vt = np.linalg.svd(R)
        T[:, :3, :3] = U @ Vt
        T[:, :3, 3] *= length_scale
        T[:, 3] = [0, 0, 0, 1.0]
        out[b] = T
    return data[:, 0].copy(), out


def sto_kinematics(path, side: str = "right", femur: str = "femur_distal_r", tibia: str = "tibia_proximal_r",
                   patella: str | None = "patella_r", anatomical: dict[str, np.ndarray] | None = None,
                   translation: str = "floating", time_scale: float = 1.0) -> dict[str, np.ndarray]:
    """Kinematics table of a measured/simulated OpenSim body-transformation trial.

    The body frames are taken as the anatomical frames unless ``anatomical``
    gives, per body name, a (4, 4) anatomical frame *in that body's frame*
    (mm).  The OpenSim-JAM knee bodies (femur_distal_r, tibia_proximal_r,
    patella_r) already follow x anterior, y superior, z right.

    Returns
    -------
    table with time_s (file time x ``time_scale``), tf_* and (if ``patella``
    is in the file) pf_* columns.
    """
    side = check_side(side)
    t, T = read_sto_transforms(path)
    for b in (femur, tibia):
        if b not in T:
            raise KneeprepError(f"{path}: no body {b!r}; bodies: {sorted(T)}")
    anat = anatomical or {}

    def glob(b):
        return T[b] @ np.asarray(anat.get(b, np.eye(4)), float)

    table = {"time_s": t * time_scale}
    table.update(grood_suntay(glob(femur), glob(tibia), side, translation))
    if patella and patella in T:
        table.update(patellofemoral(glob(femur), glob(patella), side, translation))
    return table


# ------------------------------------------------- from Model + Results ----
def anatomical_frames(model, results, names: dict[str, str] | None = None,
                      anatomical: dict[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
    """Anatomical frames (n, 4, 4) in the model frame of femur, tibia and (if present) patella.

    ``names`` maps the roles "femur", "tibia", "patella" to body names
    (default: the same names).  ``anatomical`` optionally replaces a role's
    ``RigidBody.anatomical_frame`` with a (4, 4) frame (model frame,
    reference pose), e.g. to put the patellar origin at the patella.
    """
    names = {"femur": "femur", "tibia": "tibia", "patella": "patella", **(names or {})}
    out = {}
    for role, bname in names.items():
        have_model = any(b.name == bname for b in model.bodies)
        have_res = bname in results.body_names
        if not (have_model and have_res):
            if role == "patella":
                continue
            raise KneeprepError(f"{role} body {bname!r} missing from the {'model' if not have_model else 'results'}")
        i = results.body_names.index(bname)
        A = (anatomical or {}).get(role, model.body(bname).anatomical_frame)
        out[role] = frames_in_global(results.body_poses[:, i], A)
    return out


def _side(model, side):
    if side is None:
        side = (model.meta or {}).get("side")
        if side is None:
            raise KneeprepError(f"model {model.name!r}: side not given and model.meta has no 'side'")
    return check_side(side)


def kinematics_table(model, results, side: str | None = None, translation: str = "floating",
                     names: dict[str, str] | None = None,
                     anatomical: dict[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
    """Kinematics table of a simulation (results contract columns, then extras).

    Parameters
    ----------
    model : kneeprep.model.model.Model (bodies with anatomical_frame)
    results : kneeprep.model.results.Results
    side : "right"/"left"; default ``model.meta["side"]``
    translation : Grood-Suntay translation convention (see kinematics)
    names : role -> body name overrides (femur, tibia, patella)
    anatomical : role -> (4, 4) anatomical frame overrides (see anatomical_frames)

    Returns
    -------
    dict: time_s, tf_* (6), pf_* (6, if a patella body exists), then
    quadriceps_N (if a quadriceps actuator exists), <structure>_N per
    ligament structure, tf_medial_contact_N, tf_lateral_contact_N,
    pf_contact_N (if contact output exists), applied_* (if force/torque loads
    on the tibia or femur exist).  Each (n,).
    """
    side = _side(model, side)
    fr = anatomical_frames(model, results, names, anatomical)
    n = len(results.time)
    table = {"time_s": np.asarray(results.time, float)}
    table.update(grood_suntay(fr["femur"], fr["tibia"], side, translation))
    if "patella" in fr:
        table.update(patellofemoral(fr["femur"], fr["patella"], side, translation))
    q = _forces.quadriceps_force(model, results)
    if q is not None:
        table["quadriceps_N"] = q
    for k, v in _forces.ligament_forces(model, results).items():
        if k in table:
            raise KneeprepError(f"structure column {k!r} collides with a kinematics column")
        table[k] = v
    nm = {"femur": "femur", "tibia": "tibia", "patella": "patella", **(names or {})}
    c = _forces.contact_summary(model, results, fr["tibia"], side, fr.get("patella"), femur=nm["femur"],
                                tibia_bodies=(nm["tibia"], "fibula"), patella=nm["patella"])
    for k in ("tf_medial_contact_N", "tf_lateral_contact_N", "pf_contact_N"):
        if k in c:
            table[k] = c[k]
    table.update(_forces.applied_loads(model, results, fr["femur"], fr["tibia"], side, femur=nm["femur"],
                                       tibia_bodies=(nm["tibia"], "fibula")))
    assert all(len(v) == n for v in table.values())
    return table


def forces_table(model, results, side: str | None = None, names: dict[str, str] | None = None,
                 anatomical: dict[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
    """Forces table: time_s, tf_flexion_deg (for plotting), quadriceps_N, <structure>_N, the
    total-ligament-force split (lig_*), and all contact outputs with centres of pressure
    (see kneeprep.post.forces).  Each (n,)."""
    side = _side(model, side)
    fr = anatomical_frames(model, results, names, anatomical)
    nm = {"femur": "femur", "tibia": "tibia", "patella": "patella", **(names or {})}
    table = {"time_s": np.asarray(results.time, float),
             "tf_flexion_deg": grood_suntay(fr["femur"], fr["tibia"], side)["tf_flexion_deg"]}
    q = _forces.quadriceps_force(model, results)
    if q is not None:
        table["quadriceps_N"] = q
    table.update(_forces.ligament_forces(model, results))
    if results.spring_names:
        table.update(_forces.total_ligament_force(model, results, fr["tibia"], side, femur=nm["femur"],
                                                  tibia_bodies=(nm["tibia"], "fibula")))
    table.update(_forces.contact_summary(model, results, fr["tibia"], side, fr.get("patella"), femur=nm["femur"],
                                         tibia_bodies=(nm["tibia"], "fibula"), patella=nm["patella"]))
    return table

"""Laxity envelopes from kinematics tables, and the literature reference values.

A laxity test applies a load (anterior force, valgus or external torque)
that goes to a positive and a negative peak at one or more flexion angles.
The envelope at a flexion angle is the displacement at the positive peak, at
the negative peak and at zero load, and the total laxity (positive minus
negative), all from the kinematics columns (same signs).
"""
from __future__ import annotations

import csv
from importlib import resources
from pathlib import Path

import numpy as np

from kneeprep.errors import KneeprepError

#: dof -> (load column, displacement column, load unit label, displacement unit label)
DOFS = {"ap": ("applied_anterior_N", "tf_anterior_mm", "N", "mm"),
        "vv": ("applied_valgus_Nm", "tf_valgus_deg", "N m", "deg"),
        "ie": ("applied_external_Nm", "tf_external_deg", "N m", "deg")}
#: a dof whose largest |load| is below this is not loaded (N for ap, N m for vv/ie): projections of a load
#: on the other axes are round-off, not a test
MIN_PEAK = {"ap": 1.0, "vv": 0.1, "ie": 0.1}
ENVELOPE_COLUMNS = ("flexion_deg", "load_pos", "disp_pos", "load_neg", "disp_neg", "disp_zero", "total")


def laxity_envelope(table: dict[str, np.ndarray], dof: str, bin_deg: float = 5.0, peak_fraction: float = 0.95,
                    zero_fraction: float = 0.05) -> dict[str, np.ndarray] | None:
    """Laxity envelope of one degree of freedom.

    Parameters
    ----------
    table : kinematics table (tf_flexion_deg, the dof's load and displacement columns)
    dof : "ap" (mm under N), "vv" or "ie" (deg under N m)
    bin_deg : frames are grouped by flexion rounded to this step (deg)
    peak_fraction : a bin has a positive (negative) peak when its largest
        (smallest) load reaches this fraction of the table's; its peak frames
        are those within 0.5 % of the bin's extreme load
    zero_fraction : a frame is unloaded when |load| <= this fraction of the peak

    Returns
    -------
    dict of (k,) arrays (ENVELOPE_COLUMNS; displacements in the dof's unit,
    NaN where a bin lacks that load level) with one entry per flexion bin, or
    None when the table does not load this dof (peak |load| below MIN_PEAK).
    """
    if dof not in DOFS:
        raise KneeprepError(f"laxity dof must be one of {sorted(DOFS)}, got {dof!r}")
    lc, dc = DOFS[dof][:2]
    if lc not in table or dc not in table or "tf_flexion_deg" not in table:
        return None
    L, D, F = (np.asarray(table[c], float) for c in (lc, dc, "tf_flexion_deg"))
    ok = np.isfinite(L) & np.isfinite(D) & np.isfinite(F)
    if not ok.any():
        return None
    L, D, F = L[ok], D[ok], F[ok]
    lmax, lmin = L.max(), L.min()
    peak = max(abs(lmax), abs(lmin))
    if peak < MIN_PEAK[dof]:
        return None
    bins = np.round(F / bin_deg) * bin_deg
    rows = {k: [] for k in ENVELOPE_COLUMNS}
    for b in np.unique(bins):
        m = bins == b
        # the peak frames of this bin: within 0.5 % of its largest (smallest) load, which must reach
        # peak_fraction of the table's
        bmax, bmin = L[m].max(), L[m].min()
        pos = m & (L >= 0.995 * bmax) & (bmax > 0) & (bmax >= peak_fraction * lmax)
        neg = m & (L <= 0.995 * bmin) & (bmin < 0) & (bmin <= peak_fraction * lmin)
        if not (pos.any() or neg.any()):
            continue
        # the unloaded reference: the last unloaded frame before the load first rises in this bin
        idx = np.flatnonzero(m)
        loaded = idx[np.abs(L[idx]) > zero_fraction * peak]
        before = idx[(idx < loaded[0]) & (np.abs(L[idx]) <= zero_fraction * peak)] if len(loaded) else idx[:0]
        zer = np.zeros_like(m)
        if len(before):
            zer[before[-1]] = True
        mean = lambda s: float(np.mean(D[s])) if s.any() else np.nan  # noqa: E731
        rows["flexion_deg"].append(float(b))
        rows["load_pos"].append(float(np.mean(L[pos])) if pos.any() else np.nan)
        rows["disp_pos"].append(mean(pos))
        rows["load_neg"].append(float(np.mean(L[neg])) if neg.any() else np.nan)
        rows["disp_neg"].append(mean(neg))
        rows["disp_zero"].append(mean(zer))
        rows["total"].append(mean(pos) - mean(neg))
    if not rows["flexion_deg"]:
        return None
    return {k: np.asarray(v, float) for k, v in rows.items()}


#: a run whose tibia moves more than this along the superior axis [mm] came apart (subluxation):
#: the laxity runs, the gait sweeps and the report summary all flag it with this limit
MAX_SEPARATION_MM = 10.0


def joint_separation(table: dict[str, np.ndarray]) -> float:
    """Largest change of tf_superior_mm from the run's first (reference-pose) frame [mm] (NaN if
    no value is finite): the distraction of the tibia from its reference pose; tens of mm means
    the joint came apart (subluxation), not a laxity.  Measured from the first frame, not from
    zero: the Grood-Suntay origins of a specimen need not coincide (the sample knee's sit 31 mm
    apart along the superior axis)."""
    s = np.asarray(table["tf_superior_mm"], float)
    fin = np.flatnonzero(np.isfinite(s))
    if not fin.size:
        return float("nan")
    return float(np.nanmax(np.abs(s - s[fin[0]])))


def merge_tables(tables: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Concatenate tables row-wise on their common columns (several laxity cases of one condition)."""
    if not tables:
        return {}
    common = [c for c in tables[0] if all(c in t for t in tables[1:])]
    return {c: np.concatenate([np.asarray(t[c], float) for t in tables]) for c in common}


def literature_path() -> Path:
    """Path of the bundled literature table (kneeprep/data/literature/laxity_reference_values.csv)."""
    return Path(str(resources.files("kneeprep") / "data" / "literature" / "laxity_reference_values.csv"))


def read_literature(path=None) -> list[dict]:
    """Rows of the literature laxity table, each with an added ``dof`` and ``kind``.

    kind: "total" (total laxity, e.g. total AP laxity), "anterior",
    "internal", "external" (one direction), "acl_increase" (ACL-deficient minus
    intact), or "other".  ``value`` is a float, ``flexion_deg`` a float.
    """
    p = Path(path) if path is not None else literature_path()
    if not p.is_file():
        raise KneeprepError(f"{p}: literature table not found")
    with open(p, newline="") as fh:
        rows = list(csv.DictReader(fh))
    need = {"source", "test", "flexion_deg", "quantity", "value", "unit"}
    if rows and not need <= set(rows[0]):
        raise KneeprepError(f"{p}: columns {sorted(need - set(rows[0]))} missing")
    out = []
    for r in rows:
        test, q = r["test"].lower(), r["quantity"].lower()
        dof = "ap" if ("anterior" in test or test.startswith("ap")) else "vv" if "valgus" in test else \
            "ie" if "rotation" in test else None
        if "increase" in q or "minus" in q:
            kind = "acl_increase"
        elif "total" in q:
            kind = "total"
        elif "internal" in test or q.strip() == "ir":
            kind = "internal"
        elif "external" in test or q.strip() == "er":
            kind = "external"
        elif dof == "ap":
            kind = "anterior"        # KT-1000 manual maximum: an anterior drawer measurement
        else:
            kind = "other"
        try:
            value, flex = float(r["value"]), float(r["flexion_deg"])
        except ValueError:
            raise KneeprepError(f"{p}: row {r!r}: value/flexion_deg not numeric") from None
        out.append({**r, "dof": dof, "kind": kind, "value": value, "flexion_deg": flex})
    return out

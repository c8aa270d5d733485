"""Residuals between simulated and measured kinematics tables.

A *table* is a dict of 1-D numpy arrays keyed by results-contract column names
(``time_s``, ``tf_flexion_deg``, ... see docs/post.md).  Residual = model minus
measured, in the units of the column (deg or mm).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import KneeprepError

TF_DOFS = ("tf_flexion_deg", "tf_valgus_deg", "tf_external_deg", "tf_lateral_mm", "tf_anterior_mm", "tf_superior_mm")
PF_DOFS = ("pf_flexion_deg", "pf_lateral_tilt_deg", "pf_lateral_spin_deg", "pf_lateral_mm", "pf_anterior_mm", "pf_superior_mm")
DOFS = TF_DOFS + PF_DOFS


def dof_unit(dof: str) -> str:
    return "deg" if dof.endswith("_deg") else "mm"


def align(sim: dict, meas: dict, by: str = "time_s", dofs: tuple[str, ...] | None = None,
          trial: str = "measured") -> tuple[np.ndarray, dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Interpolate the simulated table onto the measured samples of the
    independent variable ``by`` (time, cycle % or a flexion column).

    Returns (x, sim_on_x, meas_on_x) restricted to the overlap of both ranges.
    Raises KneeprepError when the ranges do not overlap or a column is missing.
    """
    for name, tab in (("simulated", sim), (trial, meas)):
        if by not in tab:
            raise KneeprepError(f"{name} table has no column {by!r} to align on (columns: {sorted(tab)})")
    xs = np.asarray(sim[by], float)
    xm = np.asarray(meas[by], float)
    if by != "time_s":  # flexion-aligned: sort the simulated curve
        order = np.argsort(xs)
        xs = xs[order]
        sim = {k: np.asarray(v)[order] for k, v in sim.items() if np.ndim(v) == 1 and len(v) == len(order)}
    lo, hi = max(xs.min(), np.nanmin(xm)), min(xs.max(), np.nanmax(xm))
    if not lo < hi:
        raise KneeprepError(f"{trial}: {by} range [{np.nanmin(xm):.3g}, {np.nanmax(xm):.3g}] does not overlap the "
                            f"simulated range [{xs.min():.3g}, {xs.max():.3g}]")
    keep = (xm >= lo) & (xm <= hi)
    if keep.sum() < 3:
        raise KneeprepError(f"{trial}: fewer than 3 measured frames inside the simulated {by} range")
    x = xm[keep]
    dofs = dofs or tuple(d for d in DOFS if d in meas and d in sim)
    if not dofs:
        raise KneeprepError(f"{trial}: no kinematics column in common with the simulation")
    s_on, m_on = {}, {}
    for d in dofs:
        if d not in sim:
            raise KneeprepError(f"simulated table has no column {d!r}")
        if d not in meas:
            raise KneeprepError(f"{trial}: no column {d!r}")
        s_on[d] = np.interp(x, xs, np.asarray(sim[d], float))
        m_on[d] = np.asarray(meas[d], float)[keep]
    return x, s_on, m_on


@dataclass
class DofStats:
    rms: float
    max: float
    min: float
    n: int

    def as_dict(self) -> dict:
        return {"rms": self.rms, "max": self.max, "min": self.min, "n": self.n}


def stats(res: np.ndarray) -> DofStats:
    """RMS and [max, min] of a residual (model minus measured), NaNs ignored."""
    r = np.asarray(res, float)
    r = r[np.isfinite(r)]
    if r.size == 0:
        return DofStats(float("nan"), float("nan"), float("nan"), 0)
    return DofStats(float(np.sqrt(np.mean(r * r))), float(r.max()), float(r.min()), int(r.size))


def residual_table(sim_on: dict, meas_on: dict) -> dict[str, np.ndarray]:
    return {d: sim_on[d] - meas_on[d] for d in sim_on}


def per_phase(x: np.ndarray, res: dict[str, np.ndarray], edges: list[float]) -> list[dict]:
    """Residual statistics per phase ``[edges[i], edges[i+1])`` of the independent variable."""
    out = []
    for a, b in zip(edges[:-1], edges[1:]):
        m = (x >= a) & (x < b) if b != edges[-1] else (x >= a) & (x <= b)
        out.append({"from": float(a), "to": float(b),
                    "dofs": {d: stats(r[m]).as_dict() for d, r in res.items()}})
    return out


def structure(res: dict[str, np.ndarray], regressors: dict[str, np.ndarray]) -> dict[str, dict[str, float]]:
    """Pearson correlation of each DOF's residual with each regressor
    (flexion angle, joint load, velocity, phase, ...). NaN where undefined."""
    out: dict[str, dict[str, float]] = {}
    for d, r in res.items():
        row = {}
        for name, x in regressors.items():
            x = np.asarray(x, float)
            ok = np.isfinite(r) & np.isfinite(x)
            if ok.sum() < 3 or np.std(r[ok]) == 0 or np.std(x[ok]) == 0:
                row[name] = float("nan")
            else:
                row[name] = float(np.corrcoef(r[ok], x[ok])[0, 1])
        out[d] = row
    return out

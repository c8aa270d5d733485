"""Aligning a measured trial's independent variable with the simulation's.

``cycle`` alignment is for trials whose frames are one cycle of a periodic
protocol (dynamic MRI reconstructs phase-binned frames of a repeated motion, so
its "time" is a frame number): both tables get a ``cycle_pct`` column, the
simulated one from the chosen simulated cycle, the measured one from its frame
order plus the phase offset that best matches the prescribed flexion. The
offset is reported: it is a fitted alignment, not a model parameter.
"""
from __future__ import annotations

import numpy as np

from ..errors import KneeprepError


def cycle_align(meas: dict, sim: dict, start_s: float, period_s: float, by: str = "tf_flexion_deg",
                name: str = "measured") -> tuple[dict, dict, dict]:
    """Return (meas, sim) copies with a ``cycle_pct`` column and the alignment record."""
    t = np.asarray(sim["time_s"], float)
    win = (t >= start_s - 1e-9) & (t <= start_s + period_s + 1e-9)
    if win.sum() < 10:
        raise KneeprepError(f"{name}: the simulation has fewer than 10 frames in the cycle "
                            f"[{start_s}, {start_s + period_s}] s (simulated {t[0]:.3g}..{t[-1]:.3g} s)")
    s = {k: np.asarray(v)[win] for k, v in sim.items() if np.ndim(v) == 1 and len(v) == len(t)}
    s["cycle_pct"] = (s["time_s"] - start_s) / period_s * 100.0
    n = len(meas[by])
    base = np.arange(n) / n * 100.0
    sx, sy = s["cycle_pct"], s[by]
    best = (np.inf, 0.0)
    for phase in np.arange(0.0, 100.0, 0.1):
        x = (base + phase) % 100.0
        err = np.nanmean((np.interp(x, sx, sy) - meas[by]) ** 2)
        if err < best[0]:
            best = (err, phase)
    m = {k: np.asarray(v) for k, v in meas.items()}
    m["cycle_pct"] = (base + best[1]) % 100.0
    order = np.argsort(m["cycle_pct"])
    m = {k: v[order] for k, v in m.items()}
    rec = {"method": "cycle", "start_s": start_s, "period_s": period_s, "phase_pct": float(best[1]),
           "flexion_rms_deg": float(np.sqrt(best[0])), "frames": n}
    return m, s, rec

"""Sanity checks on measured trials before any fitting.

Problems that must be named, never fitted away: missing or NaN frames, lengths
in metres instead of millimetres, a left knee labelled right (or the reverse),
and a trial that does not overlap the simulated range (see residuals.align).
"""
from __future__ import annotations

import numpy as np

from ..errors import KneeprepError
from .residuals import DOFS

_SIDE_DOFS = ("tf_valgus_deg", "tf_external_deg", "tf_lateral_mm")


def check_frames(table: dict, name: str, dofs: tuple[str, ...] | None = None) -> dict:
    """Drop frames with NaN in the checked DOFs; raise if too few are left.
    Returns the cleaned table and records how many frames were dropped."""
    dofs = dofs or tuple(d for d in DOFS if d in table)
    if not dofs:
        raise KneeprepError(f"{name}: no kinematics column (expected some of {', '.join(DOFS)})")
    n = len(next(iter(table.values())))
    bad = np.zeros(n, bool)
    for d in dofs:
        bad |= ~np.isfinite(np.asarray(table[d], float))
    if bad.all():
        raise KneeprepError(f"{name}: every frame has a missing or NaN value in {list(dofs)}")
    if bad.sum() > 0.5 * n:
        raise KneeprepError(f"{name}: {int(bad.sum())} of {n} frames have missing or NaN values; "
                            f"first bad frame index {int(np.argmax(bad))}")
    out = {k: np.asarray(v)[~bad] for k, v in table.items()}
    out["_dropped_frames"] = np.array([int(bad.sum())])
    return out


def check_units(meas: dict, sim: dict, name: str) -> None:
    """A translation range 1000x smaller than the simulated one (with angles agreeing)
    means the trial is in metres."""
    for d in ("tf_anterior_mm", "tf_superior_mm", "tf_lateral_mm"):
        if d not in meas or d not in sim:
            continue
        rm = float(np.nanmax(meas[d]) - np.nanmin(meas[d]))
        rs = float(np.nanmax(sim[d]) - np.nanmin(sim[d]))
        am = float(np.nanmax(np.abs(meas[d])))
        as_ = float(np.nanmax(np.abs(sim[d])))
        if as_ > 0.5 and am < 0.05 * as_ and (rs == 0 or rm < 0.01 * rs + 1e-12 or am < 0.1):
            raise KneeprepError(
                f"{name}: column {d} spans {rm:.4g} (max |{am:.4g}|) against {rs:.4g} (max |{as_:.4g}|) simulated: "
                f"the trial looks like it is in metres, not millimetres (multiply translations by 1000)")


def check_side(meas: dict, sim: dict, name: str, min_corr: float = 0.6) -> None:
    """The side-dependent DOFs (valgus, external, lateral) of a mislabelled knee
    are mirrored: each correlates strongly *negatively* with the model."""
    neg = []
    for d in _SIDE_DOFS:
        if d not in meas or d not in sim:
            return
        a = np.asarray(meas[d], float)
        b = np.asarray(sim[d], float)
        if a.size != b.size:
            return
        if np.std(a) < 1e-9 or np.std(b) < 1e-9:
            return
        neg.append(np.corrcoef(a, b)[0, 1])
    if len(neg) == len(_SIDE_DOFS) and all(c < -min_corr for c in neg):
        raise KneeprepError(
            f"{name}: varus-valgus, internal-external and medial-lateral all run opposite to the model "
            f"(correlations {', '.join(f'{c:.2f}' for c in neg)}): side mismatch — the trial looks like the "
            f"other knee (left labelled right or the reverse)")

"""Restarts of the local quality optimisation (``morph.optimize_quality``) from deterministically
jittered copies of its input (session 9, S9-H3).

The optimisation is a greedy search: each node of a poor element keeps the best of 29 trial
moves, so a 1e-3 mm change of the input can make another trial win at one node and send a region
down another path (docs/meshing.md, session 9, S9-H2: the closed femoral's whole noise spread
starts there).  ``restarted`` runs the optimisation on the input itself and on ``k`` copies
jittered by ``sigma`` mm (seeded: the same input gives the same output), and keeps the result
with the best key ``(inverted elements, -worst scaled Jacobian, -its 1st percentile, -worst
score, elements scored below target)`` (``opt_key``; score: the optimisation's own).  The unjittered run is one of the candidates, so by that key
the result is never worse than the plain optimisation's.

Off by default (``RESTARTS = 0``); see docs/meshing.md, session 9 (S9-H3) for the measurement.
"""
from __future__ import annotations

import numpy as np

#: Jittered restarts of ``morph.optimize_quality`` (0: off, today's single greedy run).
RESTARTS = 0
#: Standard deviation [mm] of the Gaussian jitter of the restarts' inputs.
JITTER_MM = 1e-3
#: Seed of the first restart's jitter (restart i uses JITTER_SEED + i).
JITTER_SEED = 9001
#: Trial step sizes of ``optimize_quality`` in units of the median edge length (default: today's
#: 0.3 and 0.1), and the trial directions: the (a, b, c) in {-1, 0, 1}^3 with |a| + |b| + |c| in
#: DIR_NORMS (default (1, 3): the 6 axes and 8 diagonals; (1, 2, 3): all 26).
STEPS = np.array([0.3, 0.1])
DIR_NORMS = (1, 3)


def opt_key(score: np.ndarray, sj_min_corner: np.ndarray, target: float) -> tuple:
    """Ranking key of an optimisation result, smaller is better: (number of inverted elements
    (corner scaled Jacobian <= 0), minus the worst scaled Jacobian, minus the 1st percentile
    scaled Jacobian, minus the worst score, number of elements with score below ``target``).
    The scaled Jacobian (the issue's targets) comes before the optimisation's score; the count
    below target comes last (first, it picked a sample femoral run whose worst element was 0.27
    instead of 0.33: docs/meshing.md, session 9, S9-H3)."""
    score = np.asarray(score, float); sj = np.asarray(sj_min_corner, float)
    return (int((sj <= 0).sum()), -float(sj.min()), -float(np.quantile(sj, 0.01)),
            -float(score.min()), int((score < target).sum()))


def jittered(X, proj, sigma: float, seed: int):
    """A copy of ``X`` with Gaussian noise of ``sigma`` mm on every node that is not fixed; nodes
    of a projector group go back onto their target part (the group's projection) and the
    projector's ``post`` (column coupling) is applied, as in the optimisation's own trials."""
    rng = np.random.default_rng(seed)
    Y = np.asarray(X, float) + rng.normal(0.0, sigma, np.shape(X))
    fixed = getattr(proj, "fixed", None)
    if fixed is not None:
        fixed = np.asarray(fixed, bool)
        Y[fixed] = np.asarray(X, float)[fixed]
    for _, (idx, fn) in proj.groups.items():
        if fn is not None and len(idx):
            idx = np.asarray(idx)
            if fixed is not None:
                idx = idx[~fixed[idx]]
            if len(idx):
                Y[idx] = fn(Y[idx])[0]
    post = getattr(proj, "post", None)
    return post(Y) if post is not None else Y


def restarted(opt, X, elements, topo, proj, k: int, sigma: float = JITTER_MM,
              seed: int = JITTER_SEED, **kw):
    """The best (``opt_key``) of ``opt(X, ...)`` and ``opt(jittered(X, proj, sigma, seed + i),
    ...)`` for i < k; ``opt`` is ``morph.optimize_quality`` (called with ``restarts=0``).
    Returns (X, info) with info: keys of every candidate (unjittered first) and the index kept."""
    from kneeprep.geometry.morph import _opt_score
    from kneeprep.geometry.untangle import corner_sj_min
    el = np.ascontiguousarray(elements, np.int64)
    target = kw.get("target", 0.55)
    ar_scale = kw.get("ar_scale", 5.0); len_cap = kw.get("len_cap", None)
    best = None; keys = []
    for i in range(k + 1):
        Xi = X if i == 0 else jittered(X, proj, sigma, seed + i - 1)
        Y = opt(Xi, elements, topo, proj, restarts=0, **kw)
        Yc = np.ascontiguousarray(Y, float)
        key = opt_key(_opt_score(Yc, el, ar_scale, len_cap), corner_sj_min(Yc, el), target)
        keys.append(key)
        if best is None or key < best[0]:  # ties: the earlier candidate (unjittered first)
            best = (key, i, Y)
    return best[2], dict(keys=keys, kept=best[1])

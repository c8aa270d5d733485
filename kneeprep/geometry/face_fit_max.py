"""Worst-sample (minimax) fit of the bilinear boundary faces to the target.

The least-squares face fit (``morph.fit_faces``) zeroes the shape-function-weighted mean offset
of every node's face samples; where the target has a feature narrower than an element (a
rounded corner under a sharp mesh edge, a label-map step between two edge nodes, a lip at a
plate rim under one deep quad) the mean is near zero while one sample stays far off.  Here the
nodes near such samples move along their normals by an iteratively re-weighted fit whose weights
grow as |offset|^(p - 2) (IRLS for the L_p norm, p large ~ the maximum), and a node move is kept
only if the largest sample distance of the faces around the node does not grow and no element
quality guard is broken (the same guards as the least-squares fit).
"""
from __future__ import annotations

import numpy as np

__all__ = ["face_samples_weights", "fit_faces_max", "FACE_FIT_MAX_FROM"]

# nodes move when their faces have a sample farther than this fraction of max_max_distance
FACE_FIT_MAX_FROM = 0.6
# quality guard of the moves: scaled Jacobian not below min(its value, this)
FACE_FIT_MAX_GUARD = 0.5


def face_samples_weights(n: int = 5) -> np.ndarray:
    """Bilinear shape functions at an n x n grid of face parameters, corners and edges included.

    Returns
    -------
    ndarray, shape (n * n, 4)
        N[s, c] for sample s and face corner c (corner order 0, 1, 2, 3 counter-clockwise);
        each row sums to 1.
    """
    if n < 2:
        raise ValueError(f"face_samples_weights: n must be >= 2, got {n}")
    s = np.linspace(0.0, 1.0, n)
    u, v = (a.ravel() for a in np.meshgrid(s, s))
    return np.stack([(1 - u) * (1 - v), u * (1 - v), u * v, (1 - u) * v], 1)


def _aspect(Y, elements):
    from kneeprep.geometry.morph import HEX_EDGES
    L = np.linalg.norm(Y[elements[:, HEX_EDGES[:, 1]]] - Y[elements[:, HEX_EDGES[:, 0]]], axis=2)
    return L.max(1) / np.maximum(L.min(1), 1e-300)


def fit_faces_max(X, elements, face_sets, n_iter: int = 10, p: float = 8.0, d_from: float = 0.3,
                  omega: float = 0.7, max_step: float = 0.1, guard: float = 0.5,
                  ar_guard: float = 10.0, n_samples: int = 5):
    """Move boundary nodes along their normals to lower the largest face-to-target distances.

    Parameters
    ----------
    X : ndarray, shape (n, 3)
        Node positions (mm).
    elements : ndarray, shape (m, 8)
        Hex8 connectivity.
    face_sets : list of (quads (k, 4) int, closest-point function)
        Boundary quads (outward) and the function giving the closest target points of
        (j, 3) points as its first return value (as for ``morph.fit_faces``).
    n_iter : int
        Sweeps.
    p : float
        Exponent of the L_p norm the re-weighting approximates (weights |r|^(p - 2)).
    d_from : float
        Only nodes whose faces have a sample farther than this (mm) from the target move.
    omega : float
        Relaxation of the weighted mean step (1 = the step that removes a uniform offset).
    max_step : float
        Largest move of a node per sweep (mm).
    guard, ar_guard : float
        A move is undone if it lowers an element's scaled Jacobian below min(its value,
        ``guard``) or raises its aspect ratio above max(its value, ``ar_guard``).
    n_samples : int
        Samples per face side (n x n, corners and edges included).

    Returns
    -------
    X : ndarray, shape (n, 3)
        New node positions.
    info : dict
        ``max_before`` / ``max_after`` (mm, over the samples of this fit), ``nodes_moved``.
    """
    from kneeprep.geometry.morph import _scaled_jacobian
    if p < 2 or n_iter < 0 or max_step <= 0 or d_from < 0:
        raise ValueError(f"fit_faces_max: need p >= 2, n_iter >= 0, max_step > 0, d_from >= 0 "
                         f"(got p={p}, n_iter={n_iter}, max_step={max_step}, d_from={d_from})")
    X = np.asarray(X, float).copy()
    n = len(X)
    N = face_samples_weights(n_samples)
    sets = [(np.asarray(q, np.int64), fn) for q, fn in face_sets if len(q)]

    def residuals(Y):
        """Per set: samples (k, s, 3), offset vectors sample - closest (k, s, 3)."""
        out = []
        for quads, fn in sets:
            P = np.einsum("sc,qcd->qsd", N, Y[quads])
            q = fn(P.reshape(-1, 3))[0].reshape(P.shape)
            out.append(P - q)
        return out

    def quad_max(res):
        return [np.linalg.norm(r, axis=2).max(1) for r in res]

    def node_max(qm):
        m = np.zeros(n)
        for (quads, _), dq in zip(sets, qm):
            for c in range(4):
                np.maximum.at(m, quads[:, c], dq)
        return m

    sj = _scaled_jacobian(X, elements)
    ar = _aspect(X, elements)
    res = residuals(X)
    qm = quad_max(res)
    nm = node_max(qm)
    max_before = float(nm.max()) if n else 0.0
    moved = np.zeros(n, bool)
    for _ in range(n_iter):
        num = np.zeros(n); den = np.zeros(n); nsum = np.zeros((n, 3))
        for (quads, _), r in zip(sets, res):
            a = X[quads]
            fnrm = np.cross(a[:, 2] - a[:, 0], a[:, 3] - a[:, 1])
            fnrm /= np.maximum(np.linalg.norm(fnrm, axis=1, keepdims=True), 1e-300)
            for c in range(4):
                np.add.at(nsum, quads[:, c], fnrm)
        nn = nsum / np.maximum(np.linalg.norm(nsum, axis=1, keepdims=True), 1e-300)
        for (quads, _), r in zip(sets, res):
            d = np.linalg.norm(r, axis=2)  # (k, s)
            for c in range(4):
                ic = quads[:, c]
                ref = np.maximum(nm[ic], 1e-12)[:, None]
                w = N[None, :, c] * (d / ref) ** (p - 2)
                off = (r * nn[ic][:, None, :]).sum(-1)  # offset along the node's normal
                np.add.at(num, ic, (w * off).sum(1))
                np.add.at(den, ic, w.sum(1))
        act = (nm > d_from) & (den > 0)
        if not act.any():
            break
        step = np.zeros(n)
        step[act] = np.clip(-omega * num[act] / den[act], -max_step, max_step)
        Xn = X + step[:, None] * nn
        while True:
            sjn = _scaled_jacobian(Xn, elements)
            arn = _aspect(Xn, elements)
            bad = ((sjn < np.minimum(sj, guard)) & (sjn < sj - 1e-9)) | \
                ((arn > np.maximum(ar, ar_guard)) & (arn > ar + 1e-9))
            back = np.unique(elements[bad]) if bad.any() else np.zeros(0, np.int64)
            resn = residuals(Xn)
            qmn = quad_max(resn)
            # a quad whose largest sample distance grows past d_from: its moved nodes go back
            worse = [quads[(qn > qo + 1e-9) & (qn > d_from)].ravel()
                     for (quads, _), qo, qn in zip(sets, qm, qmn)]
            back = np.union1d(back, np.concatenate(worse + [np.zeros(0, np.int64)]))
            back = back[(Xn[back] != X[back]).any(1)]
            if len(back) == 0:
                break
            Xn[back] = X[back]
        if not (Xn != X).any():
            break
        moved |= (Xn != X).any(1)
        X = Xn
        sj, ar, res, qm = sjn, arn, resn, qmn
        nm = node_max(qm)
    return X, dict(max_before=max_before, max_after=float(nm.max()) if n else 0.0,
                   nodes_moved=int(moved.sum()))

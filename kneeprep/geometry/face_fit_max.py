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
from numba import njit

from kneeprep.geometry.morph import _closest_pt_tri
from kneeprep.geometry.morph import aspect_ratios as _aspect
from kneeprep.geometry.morph import face_samples_weights  # public here too

__all__ = ["closest_among", "face_samples_weights", "fit_faces_max", "local_candidates",
           "p1_allowance", "refine_max_distance", "refine_max_distance_of", "refine_quality",
           "refine_quality_of"]

# refine_max_distance_of: nodes move while their faces have a sample farther than
# MAX_FIT_FROM x max_max_distance; skipped when the mesh is farther than MAX_FIT_UPTO x
# max_max_distance somewhere (mm-size misses: tunnels, notches; not features of one element)
MAX_FIT_FROM = 0.8
MAX_FIT_UPTO = 2.0
# the same gate for meniscus meshes (morph passes it as ``upto``; S6-H7): a meniscus has no
# tunnels or notches, and its worst samples after the face fit are the horn tips, 0.9-1.1 mm
# off on the lenhart2015 lateral meniscus under 1e-3 mm noise; with the 1.0 mm gate both the
# quality search and the refinement were skipped there on 2 of 3 seeds (p1 0.488 / 0.460)
MAX_FIT_UPTO_MENISCUS = 3.0
# refine_max_distance_of for menisci (meniscus=True, the morph hook): sweeps (0 = the mesh
# parameter max_fit_iterations), best-ranked trials checked per node, samples per face side
# (the generic search: 6 / 3 / 5; 0 / 3 / 5 = the generic values; docs/meshing.md, S9-H1)
MAX_FIT_MENISCUS_ITERATIONS = 20
MAX_FIT_MENISCUS_CHECK = 6
MAX_FIT_MENISCUS_SAMPLES = 5
# refine_max_distance_of: elements may cross below SJ 0.5 while the 1st-percentile target
# still holds (at most p1_allowance(m) - MAX_FIT_P1_SPARE elements below 0.5, none below
# max(min_scaled_jacobian, MAX_FIT_SJ_FLOOR)), only for moves that lower the mesh's largest
# distance; off = no element crosses 0.5 (session 5)
MAX_FIT_P1_BUDGET = True
MAX_FIT_P1_SPARE = 0
# the lowest scaled Jacobian such a crossing may reach (with min_scaled_jacobian, the larger)
MAX_FIT_SJ_FLOOR = 0.35


def p1_allowance(m: int, q: float = 0.01) -> int:
    """How many of m values may lie below a threshold t with ``np.quantile(values, q)`` (linear
    interpolation) still >= t: floor(q (m - 1)) (the quantile interpolates between the sorted
    values at floor and ceil of q (m - 1), 0-based)."""
    return int(np.floor(q * (m - 1) + 1e-9)) if m > 0 else 0


def local_candidates(surf, pts):
    """Triangles of ``surf`` that can hold the closest point of any point in the ball around
    ``pts``.

    For the ball (centre c, radius R) bounding ``pts`` (k, 3) (mm), every point p in it is at
    most D = d(c) + R from the surface, so its closest point q lies within D + R of c, and the
    triangle holding q has its centroid within D + R + (its radius) of c.  The closest point
    of any point in the ball, taken over these triangles only, is therefore the exact one
    (``Surface.closest(..., exact=True)``), whatever the triangle sizes.

    Parameters
    ----------
    surf : kneeprep.geometry.morph.Surface
    pts : ndarray, shape (k, 3)

    Returns
    -------
    cand : ndarray of int64, shape (c,)
        Triangle indices.
    centre, radius : ndarray (3,), float
        The ball (mm).
    """
    pts = np.asarray(pts, float).reshape(-1, 3)
    lo, hi = pts.min(0), pts.max(0)
    c = 0.5 * (lo + hi)
    R = 0.5 * float(np.linalg.norm(hi - lo))  # the ball holds the whole bounding box
    d_c = float(surf.closest(c[None], exact=True)[1][0])
    reach = d_c + 2.0 * R
    cand, _ = ball_candidates(surf, c, reach)
    return cand, c, R


def ball_candidates(surf, c, reach: float):
    """Triangles of ``surf`` (morph.Surface) whose bounding sphere comes within ``reach`` (mm)
    of the point ``c`` (gap = |centroid - c| - radius <= reach, to a relative 1e-9): indices
    ascending (int64) and their gaps.  The same set as testing every triangle, found through
    the surface's centroid tree (a ball of ``reach`` + the largest triangle radius holds every
    such centroid), so the cost follows the triangles near ``c``, not the whole surface."""
    thr = reach * (1 + 1e-9) + 1e-9
    rall = getattr(surf, "_rall", None)
    if rall is None:
        rall = surf._rall = float(surf.radius.max()) if len(surf.radius) else 0.0
    idx = np.sort(np.asarray(surf.tree.query_ball_point(c, thr + rall + 1e-6), dtype=np.int64))
    gap = np.linalg.norm(surf.centroid[idx] - c, axis=1) - surf.radius[idx]
    keep = gap <= thr
    return idx[keep], gap[keep]


def closest_among(surf, cand, P):
    """Closest points (k, 3), distances (k,) and triangles (k,) of the points P (k, 3) over the
    triangles ``cand`` of ``surf`` only (exact when ``cand`` is ``local_candidates`` of a set of
    points whose bounding box holds P)."""
    P = np.ascontiguousarray(np.asarray(P, float).reshape(-1, 3))
    n = len(P)
    best_d = np.full(n, np.inf); best_p = np.zeros_like(P); best_f = np.zeros(n, np.int64)
    if n and len(cand):
        _closest_in(P, surf.v, surf.f, np.ascontiguousarray(cand, dtype=np.int64),
                    surf.centroid, surf.radius, best_p, best_d, best_f)
    return best_p, np.sqrt(best_d), best_f


@njit(cache=True)
def _closest_in(p, v, f, cand, cen, rad, best_p, best_d, best_f):
    """Closest points of p (n, 3) over the triangles cand (c,) (first minimum wins); a
    triangle whose bounding sphere (centre cen, radius rad) is farther than the best distance
    so far cannot hold a closer point and is skipped."""
    tmp = np.empty(3)
    for i in range(p.shape[0]):
        for j in range(cand.shape[0]):
            t = cand[j]
            dx = p[i, 0] - cen[t, 0]; dy = p[i, 1] - cen[t, 1]; dz = p[i, 2] - cen[t, 2]
            g = np.sqrt(dx * dx + dy * dy + dz * dz) - rad[t]
            if g > 0.0 and g * g > best_d[i]:
                continue
            d2 = _closest_pt_tri(p[i], v[f[t, 0]], v[f[t, 1]], v[f[t, 2]], tmp)
            if d2 < best_d[i]:
                best_d[i] = d2; best_f[i] = t
                best_p[i, 0] = tmp[0]; best_p[i, 1] = tmp[1]; best_p[i, 2] = tmp[2]


def fit_faces_max(X, elements, face_sets, n_iter: int = 10, p: float = 8.0, d_from: float = 0.3,
                  omega: float = 0.7, max_step: float = 0.1, guard: float = 0.5,
                  ar_guard: float = 10.0, n_samples: int = 5,
                  grow_to: float = 0.0):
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
    grow_to : float
        A face's largest sample distance may grow up to max(``d_from``, ``grow_to`` x the
        current largest of all); 0 = only up to ``d_from``.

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
            # a quad whose largest sample distance grows past max(d_from, grow_to x the
            # current worst): its moved nodes go back (the worst distance cannot grow)
            tau = max(d_from, grow_to * float(nm.max()))
            worse = [quads[(qn > qo + 1e-9) & (qn > tau)].ravel()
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


def _is_surface(o) -> bool:
    """A kneeprep.geometry.morph.Surface (or alike: v, f, centroid, radius, closest)."""
    return all(hasattr(o, a) for a in ("v", "f", "centroid", "radius", "closest"))



def _incidence(quad_sets, elements: np.ndarray, n: int):
    """The quads of ``quad_sets`` (list of (quads (k, 4), ...)) in one array Q (q, 4) with the
    set each belongs to, qset (q,), and per node of n the indices of the quads of Q and of the
    elements (m, 8) that use it (two lists of n lists, in increasing index order)."""
    Q = np.concatenate([qs[0] for qs in quad_sets]) if quad_sets else np.zeros((0, 4), np.int64)
    qset = np.concatenate([np.full(len(qs[0]), k) for k, qs in enumerate(quad_sets)]) \
        if quad_sets else np.zeros(0, np.int64)
    node_quads = [[] for _ in range(n)]
    for j, q in enumerate(Q):
        for c in q:
            node_quads[c].append(j)
    node_el = [[] for _ in range(n)]
    for e, hx in enumerate(elements):
        for c in hx:
            node_el[c].append(e)
    return Q, qset, node_quads, node_el

def refine_max_distance(X, elements, face_sets, n_iter: int = 6, d_from: float = 0.3,
                        steps=(0.12, 0.04), guard: float = 0.5, ar_guard: float = 10.0,
                        n_samples: int = 5, n_check: int = 3, below_max: int | None = None,
                        sj_floor: float | None = None, _d0=None):
    """Node-by-node pattern search that lowers the largest face-to-target distance locally.

    Every boundary node whose faces have a sample farther than ``d_from`` (mm) from the target
    tries moves (worst nodes first, Gauss-Seidel): along its normal both ways, toward the
    closest target point of its worst sample, and along the two tangent directions (toward /
    across that sample), each at the lengths ``steps`` (mm).  The best trial is kept if it
    lowers the largest sample distance over the node's faces and no element around the node
    drops below min(its scaled Jacobian, ``guard``) or rises above max(its aspect ratio,
    ``ar_guard``) (see ``below_max`` for the one exception).  So the largest distance of the
    whole boundary never grows and no element is inverted by it; with ``below_max`` None the
    minimum and the 1st percentile of the scaled Jacobian never fall.

    Parameters
    ----------
    X : ndarray, shape (n, 3)
        Node positions (mm).
    elements : ndarray, shape (m, 8)
        Hex8 connectivity.
    face_sets : list of (quads (k, 4) int, closest-point function or Surface[, exact function])
        As for ``morph.fit_faces``; an optional third item is an exact closest-point function
        (e.g. ``Surface.closest(p, exact=True)``): the trials are then ranked with the fast one
        and the move is decided with the exact one (the measure's distances).  A
        ``morph.Surface`` as the second item (and no third item in any set): exact closest
        points everywhere, searched per node over the triangles that can hold them
        (``local_candidates``' bound per quad): the same points as
        ``Surface.closest(p, exact=True)``, several times faster.
    n_iter : int
        Sweeps over the nodes.
    d_from : float
        Nodes move only while a sample of their faces is farther than this (mm).
    steps : sequence of float
        Trial move lengths (mm).
    guard, ar_guard : float
        Element quality guards (see above).
    n_samples : int
        Samples per face side (n x n, corners and edges included).
    n_check : int
        Best-ranked trials checked with the exact function per node.
    below_max : int or None
        None: no element may drop below min(its scaled Jacobian, ``guard``).  An int: for a
        move that lowers the mesh's largest distance, elements may drop below ``guard`` (to
        ``sj_floor`` at the lowest; one below ``guard`` may drop further, also to ``sj_floor``)
        as long as at most ``below_max`` elements of the mesh are below ``guard`` (e.g. the
        number the 1st-percentile target allows).
    sj_floor : float or None
        The lowest scaled Jacobian such a crossing may reach.
    _d0 : ndarray, shape (k, n_samples^2), optional
        The exact sample distances of all quads (sets concatenated) at X, if the caller has
        them (``refine_max_distance_of``).

    Returns
    -------
    X : ndarray, shape (n, 3)
    info : dict
        ``max_before`` / ``max_after`` (mm, over these samples), ``moves`` accepted,
        ``nodes_moved``.
    """
    from kneeprep.geometry.morph import _scaled_jacobian
    if n_iter < 0 or d_from < 0 or not len(steps) or min(steps) <= 0:
        raise ValueError(f"refine_max_distance: need n_iter >= 0, d_from >= 0 and positive "
                         f"steps (got {n_iter}, {d_from}, {steps})")
    X = np.asarray(X, float).copy()
    elements = np.asarray(elements, np.int64)
    n = len(X)
    N = face_samples_weights(n_samples)
    S = len(N)
    face_sets = [fs for fs in face_sets if len(fs[0])]
    # a Surface instead of a function: exact closest points, from a per-node candidate set
    # (local_candidates) inside the node loop: the same points, fewer triangles to search
    surfs = [fs[1] if _is_surface(fs[1]) else None for fs in face_sets]
    fns = [(lambda s_: lambda P: s_.closest(P, exact=True))(sf) if sf is not None else fs[1]
           for sf, fs in zip(surfs, face_sets)]
    sets = [(np.asarray(fs[0], np.int64), fn) for fs, fn in zip(face_sets, fns)]
    exact = [(np.asarray(fs[0], np.int64), fs[2] if len(fs) > 2 else fn)
             for fs, fn in zip(face_sets, fns)]
    has_exact = any(len(fs) > 2 for fs in face_sets)
    local = all(sf is not None for sf in surfs) and not has_exact
    if not sets:
        return X, dict(max_before=0.0, max_after=0.0, moves=0, nodes_moved=0)
    # all boundary quads in one array, with the set each belongs to
    Q, qset, node_quads, node_el = _incidence(sets, elements, n)

    def qdist(Y, qi, fx=None):
        """Sample distances of quads qi (exact function), samples and closest points (fx: per
        quad of qi, (surface, candidate triangles) for closest_among)."""
        P = np.einsum("sc,qcd->qsd", N, Y[Q[qi]])
        cp = np.empty_like(P)
        if fx is not None:
            for j, (sf, cand) in enumerate(fx):
                cp[j] = closest_among(sf, cand, P[j])[0]
            return np.linalg.norm(P - cp, axis=2), P, cp
        for k, (_, fn) in enumerate(exact):
            m = qset[qi] == k
            if m.any():
                cp[m] = fn(P[m].reshape(-1, 3))[0].reshape(-1, S, 3)
        d = np.linalg.norm(P - cp, axis=2)
        return d, P, cp

    if _d0 is not None and np.shape(_d0) == (len(Q), S):  # the caller's exact distances
        d_all = np.asarray(_d0, float)
    else:
        d_all, _, _ = qdist(X, np.arange(len(Q)))
    qmax = d_all.max(1)
    max_before = float(qmax.max())
    sj = _scaled_jacobian(X, elements)
    ar = _aspect(X, elements)
    n_below = int((sj < guard).sum())
    sj_floor = -np.inf if sj_floor is None else float(sj_floor)
    moves = 0
    moved = np.zeros(n, bool)
    stale = np.zeros(n, bool)
    st = np.asarray(steps, float)
    for _ in range(n_iter):
        nmax = np.zeros(n)
        for c in range(4):
            np.maximum.at(nmax, Q[:, c], qmax)
        act = np.flatnonzero(nmax > d_from)
        if len(act) == 0:
            break
        n_acc = 0
        for i in act[np.argsort(-nmax[act])]:
            if stale[i]:  # tried before and nothing around it has moved since
                continue
            qi = np.array(node_quads[i]); ei = np.array(node_el[i])
            fx = None
            if local:
                # per quad, the triangles that can hold the closest point of any sample of it
                # with node i anywhere in the trial cube: a sample moves at most st.max(), so
                # it stays within (the quad's largest distance now) + st.max() of the target
                dq0 = qmax[qi]  # kept up to date: the exact largest distance of each quad
                cube = X[i] + st.max() * np.array([[1.0, 1, 1], [-1, -1, -1]])
                fx = []
                for j, q in enumerate(qi):
                    bx = np.concatenate([X[Q[q]], cube])
                    lo, hi = bx.min(0), bx.max(0)
                    c = 0.5 * (lo + hi); R = 0.5 * float(np.linalg.norm(hi - lo))
                    sf = surfs[qset[q]]
                    cand, gap = ball_candidates(sf, c, R + dq0[j] + st.max())
                    fx.append((sf, cand[np.argsort(gap, kind="stable")]))
            d, P, cp = qdist(X, qi, fx)
            f0 = d.max()
            if f0 <= d_from:
                continue
            a = X[Q[qi]]
            fn_ = np.cross(a[:, 2] - a[:, 0], a[:, 3] - a[:, 1])
            nrm = fn_.sum(0); nrm /= max(np.linalg.norm(nrm), 1e-300)
            w = np.unravel_index(d.argmax(), d.shape)
            tow = cp[w] - P[w]; tow /= max(np.linalg.norm(tow), 1e-300)
            t1 = P[w] - X[i]; t1 -= nrm * (t1 @ nrm)
            if np.linalg.norm(t1) < 1e-9:
                t1 = np.cross(nrm, [1.0, 0, 0]) if abs(nrm[0]) < 0.9 else np.cross(nrm, [0, 1.0, 0])
            t1 /= np.linalg.norm(t1); t2 = np.cross(nrm, t1)
            dirs = np.stack([nrm, -nrm, tow, t1, -t1, t2, -t2])
            trials = X[i] + (st[:, None, None] * dirs[None]).reshape(-1, 3)
            # evaluate every trial's faces at once
            T = len(trials)
            # the trials are ranked on the faces with a sample beyond d_from only (the others
            # add nothing to the excess now, and can only raise a trial's maximum); the best
            # ones are then checked on all the node's faces
            wq = qmax[qi] > d_from
            if not wq.any():
                wq[:] = True
            qw = qi[wq]
            A = np.repeat(a[wq][None], T, 0)  # (T, q, 4, 3)
            pos = Q[qw] == i  # (q, 4)
            A[:, pos] = trials[:, None, :]
            PT = np.einsum("sc,tqcd->tqsd", N, A)
            cpT = np.empty_like(PT)
            if fx is not None:
                for jj, j in enumerate(np.flatnonzero(wq)):
                    sf, cand = fx[j]
                    cpT[:, jj] = closest_among(sf, cand, PT[:, jj].reshape(-1, 3))[0].reshape(
                        T, S, 3)
            for k, (_, fn) in enumerate(sets if fx is None else []):
                m = qset[qw] == k
                if m.any():
                    cpT[:, m] = fn(PT[:, m].reshape(-1, 3))[0].reshape(T, -1, S, 3)
            dT = np.linalg.norm(PT - cpT, axis=3).reshape(T, -1)
            fT = dT.max(1)
            eT = (np.maximum(dT - d_from, 0.0) ** 2).sum(1)
            e0 = float((np.maximum(d - d_from, 0.0) ** 2).sum())
            # lexicographic: the largest distance first, then the squared excess over d_from
            # (moves on a plateau of equal worst samples)
            ok = (fT <= f0 + 1e-12) & ((fT < f0 - 1e-6) | (eT < e0 * (1 - 1e-3)))
            accepted = False
            for t in np.lexsort((eT, fT))[:n_check]:
                if not ok[t]:
                    break
                Xt = X.copy(); Xt[i] = trials[t]
                f_new = fT[t]  # the trial's largest distance over the node's faces
                if has_exact or not wq.all():
                    dx = qdist(Xt, qi, fx)[0]
                    f_new = dx.max()
                    if not (dx.max() <= f0 + 1e-12 and (dx.max() < f0 - 1e-6 or float(
                            (np.maximum(dx - d_from, 0.0) ** 2).sum()) < e0 * (1 - 1e-3))):
                        continue
                sjt = _scaled_jacobian(Xt, elements[ei]); art = _aspect(Xt, elements[ei])
                if np.any((art > np.maximum(ar[ei], ar_guard)) & (art > ar[ei] + 1e-9)):
                    continue
                viol = (sjt < np.minimum(sj[ei], guard)) & (sjt < sj[ei] - 1e-9)
                if viol.any():
                    # allowed only down to sj_floor, while at most below_max elements are
                    # below the guard
                    n_new = n_below + int((sjt < guard).sum() - (sj[ei] < guard).sum())
                    # and only for a move that lowers the mesh's largest distance
                    if below_max is None or n_new > below_max or np.any(
                            viol & (sjt < sj_floor)) or \
                            f0 < float(qmax.max()) - 1e-12 or not f_new < f0 - 1e-6:
                        continue
                n_below += int((sjt < guard).sum() - (sj[ei] < guard).sum())
                X[i] = trials[t]; sj[ei] = sjt; ar[ei] = art
                qmax[qi] = qdist(X, qi, fx)[0].max(1)
                moves += 1; n_acc += 1; moved[i] = True
                accepted = True
                break
            if accepted:  # the faces around it changed: their nodes may try again
                stale[np.unique(Q[qi])] = False
            else:
                stale[i] = True
        if n_acc == 0:
            break
    return X, dict(max_before=max_before, max_after=float(qmax.max()), moves=moves,
                   nodes_moved=int(moved.sum()), n_below_guard=n_below)


def refine_max_distance_of(X, elements, measured, params, upto: float | None = None,
                           meniscus: bool = False):
    """``refine_max_distance`` on the faces as the report measures them.

    Parameters
    ----------
    X : ndarray, shape (n, 3)
        Node positions (mm).
    elements : ndarray, shape (m, 8)
    measured : list of (quads (k, 4), Surface)
        The boundary quads and the surface each is measured against.
    params : MeshParams
        ``max_fit_iterations``, ``max_max_distance``, ``min_scaled_jacobian`` (not used: the
        guard is 0.5 as in the face fit), ``max_aspect_ratio``.
    upto : float, optional
        Skipped when a sample is farther than ``upto`` x ``max_max_distance`` (default
        ``MAX_FIT_UPTO``; morph passes ``MAX_FIT_UPTO_MENISCUS`` for menisci).
    meniscus : bool
        A meniscus mesh: the search's sweeps, checked trials and face samples are
        ``MAX_FIT_MENISCUS_ITERATIONS`` (0 = ``max_fit_iterations``),
        ``MAX_FIT_MENISCUS_CHECK`` and ``MAX_FIT_MENISCUS_SAMPLES`` (S9-H1).

    Returns
    -------
    X, info : as ``refine_max_distance``; ``info["skipped"]`` says why nothing was done.
    """
    d_max = float(params.max_max_distance)
    if not any(len(q) for q, _ in measured):
        return X, dict(skipped="no measured faces")
    # the 5 x 5 samples the refinement works on, once; the report's 3 x 3 are among them
    # (parameters 0, 1/2, 1), so the largest of those decides whether to refine
    N5 = face_samples_weights(5)
    meas = [(np.asarray(q, np.int64), s) for q, s in measured if len(q)]
    d5 = [s.closest(np.einsum("sk,qkd->qsd", N5, X[q]).reshape(-1, 3), exact=True)[1].reshape(
        len(q), -1) for q, s in meas]
    sub3 = np.array([r * 5 + c for r in (0, 2, 4) for c in (0, 2, 4)])
    worst = max(float(d[:, sub3].max()) for d in d5)
    upto = _upto(upto)
    if worst > upto * d_max:
        return X, dict(skipped=f"largest distance {worst:.2f} mm > {upto} x "
                               f"max_max_distance", max_before=worst)
    if worst <= MAX_FIT_FROM * d_max:
        return X, dict(skipped="no sample farther than the threshold", max_before=worst)
    below_max = sj_floor = None
    if MAX_FIT_P1_BUDGET and params.scaled_jacobian_p1 <= 0.5:
        from kneeprep.geometry.morph import _scaled_jacobian
        sj = _scaled_jacobian(X, elements)
        allow = p1_allowance(len(sj)) - MAX_FIT_P1_SPARE
        if (sj < 0.5).sum() <= allow:  # the target holds now: it may be used, not lost
            below_max = allow
            sj_floor = max(float(params.min_scaled_jacobian), MAX_FIT_SJ_FLOOR)
    kw = dict(n_iter=params.max_fit_iterations)
    if meniscus:
        kw = dict(n_iter=MAX_FIT_MENISCUS_ITERATIONS or params.max_fit_iterations,
                  n_check=MAX_FIT_MENISCUS_CHECK, n_samples=MAX_FIT_MENISCUS_SAMPLES)
    X, info = refine_max_distance(X, elements, meas, d_from=MAX_FIT_FROM * d_max,
                                  ar_guard=params.max_aspect_ratio,
                                  below_max=below_max, sj_floor=sj_floor,
                                  _d0=np.concatenate(d5) if kw.get("n_samples", 5) == 5
                                  else None, **kw)
    info["skipped"] = None
    return X, info


def _trial_copies(X, elements, ei, i, trials):
    """Node ``i``'s elements ``elements[ei]`` on one local copy of their nodes per trial
    position of node ``i`` (``trials`` (T, 3)): (nodes (T * u, 3), elements (T * len(ei), 8)),
    the copies in trial order, so per-element values reshape to (T, len(ei))."""
    T = len(trials)
    un, loc = np.unique(elements[ei], return_inverse=True)
    loc = loc.reshape(len(ei), 8)
    XL = np.repeat(X[un][None], T, 0)
    XL[:, np.searchsorted(un, i)] = trials
    elT = (loc[None] + (np.arange(T) * len(un))[:, None, None]).reshape(-1, 8)
    return XL.reshape(-1, 3), elT


class _DistanceCap:
    """The face-distance cap of the node searches (:func:`refine_quality`,
    :func:`refine_aspect`): the incidence of the measured faces (``meas``: list of (quads,
    Surface)) and the n x n face samples."""

    def __init__(self, meas, elements, n: int, n_samples: int):
        self.meas = meas
        self.N = face_samples_weights(n_samples)
        self.Q, self.qset, self.node_quads, self.node_el = _incidence(meas, elements, n)

    def _qmax(self, Y, qi, fx):
        P = np.einsum("sc,qcd->qsd", self.N, Y[self.Q[qi]])
        return np.array([closest_among(sf, cand, P[j])[1].max()
                         for j, (sf, cand) in enumerate(fx)])

    def first_within(self, X, i: int, trials, cand_t, d_cap: float):
        """The first trial index of ``cand_t`` whose move of node ``i`` keeps the largest sample
        distance of each of the node's faces within max(``d_cap``, its value now) mm (exact
        closest points among the faces' local candidates), or None; a node on no measured face
        takes the first."""
        qi = np.array(self.node_quads[i], np.int64)
        if not len(qi):
            return cand_t[0] if len(cand_t) else None
        # every sample of these faces, at any trial, lies in this box
        box = np.concatenate([X[self.Q[qi]].reshape(-1, 3), trials])
        cands = {k: local_candidates(self.meas[k][1], box)[0] for k in np.unique(self.qset[qi])}
        fx = [(self.meas[self.qset[q]][1], cands[self.qset[q]]) for q in qi]
        cap = np.maximum(d_cap, self._qmax(X, qi, fx))
        for t in cand_t:
            xi = X[i].copy(); X[i] = trials[t]
            far = np.any(self._qmax(X, qi, fx) > cap + 1e-12)
            X[i] = xi
            if not far:
                return t
        return None


def refine_quality(X, elements, measured, guard: float = 0.5, d_cap: float = 0.4,
                   h_steps=(0.1, 0.03), n_iter: int = 4, ar_guard: float = 10.0,
                   n_samples: int = 5, n_check: int = 3):
    """Raise the scaled Jacobian of the elements below ``guard`` by moving their nodes, the
    boundary ones allowed off the target while their faces stay within ``d_cap`` of it.

    ``morph.optimize_quality`` keeps boundary nodes on the target; where the target's shape
    fixes a corner angle (a rounded edge between two target parts: the element's two faces
    there nearly coplanar) that caps the element's scaled Jacobian.  Here every node of an
    element below ``guard`` tries 14 directions (the axes and the diagonals) x ``h_steps``
    (fractions of its mean edge length), worst elements first (Gauss-Seidel); the trial that
    most raises the lowest scaled Jacobian of the node's elements is kept if no element there
    drops below min(its value, ``guard``), no aspect ratio rises above max(its value,
    ``ar_guard``), and (boundary nodes) the largest sample distance of each face of the node
    stays within max(``d_cap``, its value now) mm (n x n samples per face, exact closest
    points).  So the minimum scaled Jacobian never falls, no element newly drops below
    ``guard``, and no face moves farther than ``d_cap`` from the target.

    Parameters
    ----------
    X : ndarray, shape (n, 3)
        Node positions (mm).
    elements : ndarray, shape (m, 8)
    measured : list of (quads (k, 4), Surface)
        Boundary quads and the surface each is measured against.
    guard, d_cap, ar_guard : float
        See above (SJ, mm, AR).
    h_steps : sequence of float
        Trial lengths as fractions of the node's mean edge length.
    n_iter : int
        Sweeps.
    n_samples, n_check : int
        Samples per face side; best trials checked against the distance cap per node.

    Returns
    -------
    X : ndarray, shape (n, 3)
    info : dict
        ``below_before`` / ``below_after`` (elements below ``guard``), ``sj_min_before`` /
        ``sj_min_after``, ``moves``.
    """
    from kneeprep.geometry.morph import HEX_EDGES, _scaled_jacobian
    if n_iter < 0 or d_cap < 0 or not len(h_steps) or min(h_steps) <= 0:
        raise ValueError(f"refine_quality: need n_iter >= 0, d_cap >= 0 and positive h_steps "
                         f"(got {n_iter}, {d_cap}, {h_steps})")
    X = np.asarray(X, float).copy()
    elements = np.asarray(elements, np.int64)
    meas = [(np.asarray(q, np.int64), s) for q, s in measured if len(q)]
    dc = _DistanceCap(meas, elements, len(X), n_samples)
    node_el = dc.node_el
    dirs = np.array([(a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1)
                     if abs(a) + abs(b) + abs(c) in (1, 3)], float)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    sj = _scaled_jacobian(X, elements)
    ar = _aspect(X, elements)
    below0, min0 = int((sj < guard).sum()), float(sj.min()) if len(sj) else 0.0
    moves = 0

    for _ in range(n_iter):
        bad = np.flatnonzero(sj < guard)
        if len(bad) == 0:
            break
        order = np.argsort(sj[bad], kind="stable")
        nodes = list(dict.fromkeys(int(c) for e in bad[order] for c in elements[e]))
        n_acc = 0
        for i in nodes:
            ei = np.array(node_el[i])
            s0 = sj[ei]
            if s0.min() >= guard:
                continue
            L = np.linalg.norm(X[elements[ei][:, HEX_EDGES[:, 1]]]
                               - X[elements[ei][:, HEX_EDGES[:, 0]]], axis=2)
            h = float(np.median(L))
            trials = X[i] + (np.asarray(h_steps, float)[:, None, None] * h * dirs[None]).reshape(
                -1, 3)
            # all trials at once: the node's elements on local copies of their nodes
            T = len(trials)
            XL, elT = _trial_copies(X, elements, ei, i, trials)
            sjT = _scaled_jacobian(XL, elT).reshape(T, -1)
            arT = _aspect(XL, elT).reshape(T, -1)
            okq = ~(np.any((sjT < np.minimum(s0, guard)) & (sjT < s0 - 1e-9), axis=1) |
                    np.any((arT > np.maximum(ar[ei], ar_guard)) & (arT > ar[ei] + 1e-9), axis=1))
            vals = sjT.min(1)
            cand_t = [t for t in np.argsort(-vals, kind="stable")[:n_check]
                      if okq[t] and vals[t] > s0.min() + 1e-6]
            t = dc.first_within(X, i, trials, cand_t, d_cap) if cand_t else None
            if t is None:
                continue
            X[i] = trials[t]
            sj[ei] = sjT[t]; ar[ei] = arT[t]
            moves += 1; n_acc += 1
        if n_acc == 0:
            break
    return X, dict(below_before=below0, below_after=int((sj < guard).sum()),
                   sj_min_before=min0, sj_min_after=float(sj.min()) if len(sj) else 0.0,
                   moves=moves)


def _upto(upto):
    """The distance gate factor (``MAX_FIT_UPTO`` by default), checked."""
    upto = MAX_FIT_UPTO if upto is None else float(upto)
    if not upto > 0:
        raise ValueError(f"face_fit_max: upto={upto} (expected a positive factor of "
                         f"max_max_distance)")
    return upto


def _far_off(meas, params, upto: float) -> str | None:
    """Why the fine-tuning searches are skipped (the mesh more than ``upto`` x
    ``max_max_distance`` off the target somewhere, 3 x 3 samples per face), or None."""
    N3 = face_samples_weights(3)
    worst = max(float(s.closest(np.einsum("sk,qkd->qsd", N3, X_q).reshape(-1, 3),
                                exact=True)[1].max()) for X_q, s in meas)
    if worst > upto * float(params.max_max_distance):
        return f"largest distance {worst:.2f} mm > {upto} x max_max_distance"
    return None


def refine_quality_of(X, elements, measured, params, upto: float | None = None):
    """``refine_quality`` with the mesh stage's parameters, skipped like the worst-sample
    refinement when the mesh is more than ``MAX_FIT_UPTO`` x ``max_max_distance`` off the
    target somewhere (mm-size misses such as tunnels or notches: the mesh is not at the stage
    of fine tuning, and there hundreds of elements below 0.5 made the search cost 20-30 s).

    Parameters
    ----------
    X : ndarray, shape (n, 3)
    elements : ndarray, shape (m, 8)
    measured : list of (quads (k, 4), Surface)
    params : MeshParams
        ``quality_fit_iterations``, ``quality_fit_distance``, ``max_max_distance``,
        ``max_aspect_ratio``.
    upto : float, optional
        The gate factor (default ``MAX_FIT_UPTO``), as in ``refine_max_distance_of``.

    Returns
    -------
    X, info : as ``refine_quality``; ``info["skipped"]`` says why nothing was done.
    """
    upto = _upto(upto)
    meas = [(np.asarray(q, np.int64), s) for q, s in measured if len(q)]
    if not meas:
        return X, dict(skipped="no measured faces")
    far = _far_off([(X[q], s) for q, s in meas], params, upto)
    if far:
        return X, dict(skipped=far)
    X, info = refine_quality(X, elements, meas, d_cap=params.quality_fit_distance,
                             n_iter=params.quality_fit_iterations,
                             ar_guard=params.max_aspect_ratio)
    info["skipped"] = None
    return X, info


# refine_aspect_of (morph hook for menisci, S9-H1): elements whose aspect ratio exceeds
# MENISCUS_AR_FROM x max_aspect_ratio get their nodes moved to lower it (on;
# docs/meshing.md, "Session 9: menisci under noise (S9-H1)").  The lenhart2015 menisci on the
# noise-stable registration miss the AR target at the anterior cap's thin inner rim (height
# edges 0.14-0.18 mm against 1.3-1.7 mm along the arc), which the optimiser and the quality
# search leave at AR 10.2-12.0.
MENISCUS_AR_FIT = True
MENISCUS_AR_FROM = 0.95
MENISCUS_AR_ITERATIONS = 8
# ... elements may cross below SJ 0.5 within the 1st-percentile allowance less this many (left
# to the worst-sample refinement that follows), down to MAX_FIT_SJ_FLOOR
MENISCUS_AR_P1_BUDGET = False
MENISCUS_AR_P1_SPARE = 5


def refine_aspect(X, elements, measured, ar_from: float = 9.5, guard: float = 0.5,
                  d_cap: float = 0.4, h_steps=(0.2, 0.1, 0.04), short_steps=(0.3, 0.15),
                  n_iter: int = 8, n_samples: int = 5, n_check: int = 3,
                  below_max: int | None = None, sj_floor: float | None = None):
    """Lower the aspect ratio (longest / shortest edge) of the elements above ``ar_from`` by
    moving their nodes, the boundary ones allowed off the target while their faces stay within
    ``d_cap`` of it.

    Every node of an element above ``ar_from`` (worst elements first, Gauss-Seidel) tries the
    26 directions of a cube's faces, edges and corners x ``h_steps`` (fractions of the median
    edge length of its elements) and x ``short_steps`` (fractions of their shortest edge: an
    element of the thin inner rim has height edges of 0.1-0.2 mm, which a step of a fraction
    of the median overshoots); the trial with the lowest largest aspect ratio over the
    node's elements is kept if that value is lower than now (or, equal, the squared shortfall
    of their edges below longest / ``ar_from`` is lower), no element of the node drops
    below min(its scaled Jacobian, ``guard``) (see ``below_max`` for the exception) and
    (boundary nodes) the largest sample distance of each face of the node stays within
    max(``d_cap``, its value now) mm (n x n samples per face, exact closest points).  A move
    changes only the node's elements, so the mesh's largest aspect ratio never grows, no face
    moves farther than ``d_cap`` from the target and, with ``below_max`` None, the minimum
    scaled Jacobian never falls and no element newly drops below ``guard``.

    Parameters
    ----------
    X : ndarray, shape (n, 3)
        Node positions (mm).
    elements : ndarray, shape (m, 8)
    measured : list of (quads (k, 4), Surface)
        Boundary quads and the surface each is measured against.
    ar_from : float
        Elements above this aspect ratio are worked on.
    guard, d_cap : float
        See above (scaled Jacobian, mm).
    h_steps : sequence of float
        Trial lengths as fractions of the node's median edge length.
    short_steps : sequence of float
        Trial lengths as fractions of the shortest edge of the node's elements.
    n_iter : int
        Sweeps.
    n_samples, n_check : int
        Samples per face side; best trials checked against the distance cap per node.
    below_max : int or None
        An int: elements may drop below ``guard`` (to ``sj_floor`` at the lowest) as long as at
        most ``below_max`` elements of the mesh are below ``guard`` (the 1st-percentile
        target's allowance, as in :func:`refine_max_distance`): an element of the thin inner
        rim sitting at SJ 0.500 otherwise blocks every move of its nodes.
    sj_floor : float or None
        The lowest scaled Jacobian such a crossing may reach.

    Returns
    -------
    X : ndarray, shape (n, 3)
    info : dict
        ``above_before`` / ``above_after`` (elements above ``ar_from``), ``ar_max_before`` /
        ``ar_max_after``, ``moves``.
    """
    from kneeprep.geometry.morph import HEX_EDGES, _scaled_jacobian
    steps = tuple(h_steps) + tuple(short_steps)
    if n_iter < 0 or d_cap < 0 or not len(steps) or min(steps) <= 0 or not ar_from >= 1:
        raise ValueError(f"refine_aspect: need n_iter >= 0, d_cap >= 0, positive steps and "
                         f"ar_from >= 1 (got {n_iter}, {d_cap}, {h_steps}, {short_steps}, "
                         f"{ar_from})")
    X = np.asarray(X, float).copy()
    elements = np.asarray(elements, np.int64)
    meas = [(np.asarray(q, np.int64), s) for q, s in measured if len(q)]
    dc = _DistanceCap(meas, elements, len(X), n_samples)
    node_el = dc.node_el
    dirs = np.array([(a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1)
                     if abs(a) + abs(b) + abs(c) > 0], float)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    sj = _scaled_jacobian(X, elements)
    ar = _aspect(X, elements)
    above0 = int((ar > ar_from).sum())
    max0 = float(ar.max()) if len(ar) else 0.0
    n_below = int((sj < guard).sum())
    floor = -np.inf if sj_floor is None else float(sj_floor)
    moves = 0

    def excess(L):
        """Per element (rows of edge lengths L (k, 12)): the squared shortfall of its edges
        below longest / ar_from, summed (0 for an element at or under ar_from)."""
        return (np.maximum(L.max(1, keepdims=True) / ar_from - L, 0.0) ** 2).sum(1)

    for _ in range(n_iter):
        bad = np.flatnonzero(ar > ar_from)
        if len(bad) == 0:
            break
        order = np.argsort(-ar[bad], kind="stable")
        nodes = list(dict.fromkeys(int(c) for e in bad[order] for c in elements[e]))
        n_acc = 0
        for i in nodes:
            ei = np.array(node_el[i])
            a0 = float(ar[ei].max())
            if a0 <= ar_from:
                continue
            L = np.linalg.norm(X[elements[ei][:, HEX_EDGES[:, 1]]]
                               - X[elements[ei][:, HEX_EDGES[:, 0]]], axis=2)
            lens = np.concatenate([np.asarray(h_steps, float) * float(np.median(L)),
                                   np.asarray(short_steps, float) * float(L.min())])
            trials = X[i] + (lens[:, None, None] * dirs[None]).reshape(-1, 3)
            T = len(trials)
            XL, elT = _trial_copies(X, elements, ei, i, trials)
            sjT = _scaled_jacobian(XL, elT).reshape(T, -1)
            LT = np.linalg.norm(XL[elT[:, HEX_EDGES[:, 1]]] - XL[elT[:, HEX_EDGES[:, 0]]],
                                axis=2)
            arT = (LT.max(1) / np.maximum(LT.min(1), 1e-300)).reshape(T, -1)
            eT = excess(LT).reshape(T, -1).sum(1)
            e0 = float(excess(L).sum())
            viol = (sjT < np.minimum(sj[ei], guard)) & (sjT < sj[ei] - 1e-9)
            okq = ~viol.any(1)
            nbT = n_below + (sjT < guard).sum(1) - int((sj[ei] < guard).sum())
            if below_max is not None:  # crossings below the guard within the p1 allowance
                okq |= (nbT <= below_max) & ~np.any(viol & (sjT < floor), axis=1)
            # lexicographic, as in refine_max_distance: the largest aspect ratio first, then
            # the edges' shortfall (moves on a plateau: four equally short parallel edges
            # are lengthened one node at a time)
            vals = arT.max(1)
            okq &= (vals <= a0 + 1e-12) & ((vals < a0 - 1e-6) | (eT < e0 * (1 - 1e-3)))
            cand_t = [t for t in np.lexsort((eT, vals)) if okq[t]][:n_check]
            t = dc.first_within(X, i, trials, cand_t, d_cap) if cand_t else None
            if t is None:
                continue
            X[i] = trials[t]
            sj[ei] = sjT[t]; ar[ei] = arT[t]; n_below = int(nbT[t])
            moves += 1; n_acc += 1
        if n_acc == 0:
            break
    return X, dict(above_before=above0, above_after=int((ar > ar_from).sum()), n_below_guard=n_below,
                   ar_max_before=max0, ar_max_after=float(ar.max()) if len(ar) else 0.0,
                   moves=moves)


def refine_aspect_of(X, elements, measured, params, upto: float | None = None):
    """``refine_aspect`` with the mesh stage's parameters (elements above ``MENISCUS_AR_FROM``
    x ``max_aspect_ratio``, distance cap ``quality_fit_distance``, ``MENISCUS_AR_ITERATIONS``
    sweeps), skipped like the quality search when the mesh is more than ``upto`` x
    ``max_max_distance`` off the target somewhere.

    Returns
    -------
    X, info : as ``refine_aspect``; ``info["skipped"]`` says why nothing was done.
    """
    upto = _upto(upto)
    meas = [(np.asarray(q, np.int64), s) for q, s in measured if len(q)]
    if not meas:
        return X, dict(skipped="no measured faces")
    ar_from = MENISCUS_AR_FROM * float(params.max_aspect_ratio)
    if float(_aspect(X, np.asarray(elements, np.int64)).max()) <= ar_from:
        return X, dict(skipped="no element above the threshold")
    far = _far_off([(X[q], s) for q, s in meas], params, upto)
    if far:
        return X, dict(skipped=far)
    below_max = sj_floor = None
    if MENISCUS_AR_P1_BUDGET and params.scaled_jacobian_p1 <= 0.5:
        from kneeprep.geometry.morph import _scaled_jacobian
        sj = _scaled_jacobian(X, elements)
        allow = p1_allowance(len(sj)) - MENISCUS_AR_P1_SPARE
        if (sj < 0.5).sum() <= allow:  # the target holds now: it may be used, not lost
            below_max = allow
            sj_floor = max(float(params.min_scaled_jacobian), MAX_FIT_SJ_FLOOR)
    X, info = refine_aspect(X, elements, meas, ar_from=ar_from,
                            d_cap=params.quality_fit_distance, n_iter=MENISCUS_AR_ITERATIONS,
                            below_max=below_max, sj_floor=sj_floor)
    info["skipped"] = None
    return X, info

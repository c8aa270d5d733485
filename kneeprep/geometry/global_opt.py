"""Global, gradient-based optimisation of hex8 element quality (session 10, S10-G; on by default
for the closed label-map femoral and patellar cartilage).

``morph.optimize_quality`` is a greedy local search: every node of a poor element keeps the best
of a few trial moves.  On the closed label-map femoral and patellar cartilage its result swings
with 1e-3 mm changes of its input (docs/meshing.md, session 9), because which trial wins at one
node decides the path of a whole region.  This module moves all nodes at once down the gradient
of one smooth energy instead, so that a small change of the input gives a small change of the
output.

The energy, for nodes X (mm):

    E(X) = sum over element corners c of  q_c^p  +  w_ar * sum over elements e of
           sum over ordered pairs (k, j) of its 12 edges of max(0, l_k / l_j - ar_knee)^2

with q_c = |a| |b| |d| / h(det[a, b, d]) the inverse corner scaled Jacobian (a, b, d the three
edge vectors leaving the corner, in the order of ``kneeprep.geometry.quality.HEX_CORNERS``), and
h(t) = (t + sqrt(t^2 + 4 delta^2)) / 2 the regularised determinant of Escobar et al. 2003
("Simultaneous untangling and smoothing of tetrahedral meshes", CMAME 192: 2775-2787): h(t) ~ t
for t >> delta and stays positive for t <= 0, so an inverted corner has a large but finite
energy and the gradient leads it back.  q_c = 1 / SJ_c for a valid corner, so q^p with p > 1
weighs the worst corners most; the second term is zero below the aspect-ratio knee and grows
quadratically above it (C1).

Degrees of freedom: interior nodes move freely; a boundary node moves in the tangent space of its
target part (the column space of the numerical Jacobian of its projector: 2-D on a face, 1-D on
a rim line), its step bounded by ``trust`` x its shortest edge; nodes set by the projector's
``post`` hook (the inner nodes of coupled rim columns, on the straight line between the column's
ends) follow their ends exactly (chain rule on the linear interpolation).  After each L-BFGS-B
solve (scipy) the boundary nodes are projected back onto their targets and ``post`` is applied;
the best of the input and the rounds is returned (``better``): fewer inverted elements, then
the boundary within the distance gate of the later face refinements, then fewer element targets
unmet (min SJ, its 1st percentile, AR), then, with all three equal, none of the worst scaled
Jacobian, the aspect-ratio excess and the 1st percentile worse and one of them better.
"""
from __future__ import annotations

import time

import numpy as np
from numba import njit

from kneeprep.geometry.quality import HEX_EDGES
from kneeprep.geometry.untangle import HEX_CORNERS, projector_jacobian

#: ``morph_template`` runs ``optimize`` after the greedy local optimisation on the structures in
#: STRUCTURES when their target is closed (label-map cartilage; not an open articular sheet).
#: On since session 10 (docs/meshing.md, S10-G: pyMSKT femoral 4 -> 1 unmet, sample 2 -> 1).
ON_CLOSED = True
#: True: it runs a second time after the face fit and the refinements; a round is kept only if
#: the boundary stays within the gate below and the volume error within max(max_volume_error,
#: the error before the pass) (on since session 10: pyMSKT femoral seed 0 3 -> 1 unmet, no other
#: of 20 femoral / patellar rows changed; docs/meshing.md, S10-G).
FINAL_PASS = True
#: The final pass's distance gate: max(FINAL_GATE x max_max_distance, the largest distance before
#: it + FINAL_SLACK mm).
FINAL_GATE = 1.0
FINAL_SLACK = 0.02
#: True: each round of the final pass is followed by the morph's face fit and worst-sample
#: refinement (the ``polish`` of ``optimize``), and the better of the round and its polished
#: mesh stands for it.  The tangent moves keep each boundary node's old offset, fitted to the
#: old layout, so a round that met every element target could lie 0.08 mm past the gate (sample
#: femoral seed 1).  On since session 11: closed femoral rows 15 -> 9 unmet over pyMSKT and the
#: sample (exact and seeds 0-2), no row worse, patellar rows unchanged (docs/meshing.md, S11-P).
FINAL_POLISH = True
#: True: the final pass also runs when only the maximum distance target is unmet, and its rank
#: counts that target with the element targets and adds the distance's excess over
#: max_max_distance to the figures no round may trade (S11-P: sample femoral exact 1 -> 0
#: unmet, no other closed femoral or patellar row changed its count).  The pass stops once
#: every target is met.
FINAL_ON_DISTANCE = True
#: True: it replaces the greedy local optimisation there instead of following it.
REPLACE_GREEDY = False
#: The structures it runs on (when their target is closed, i.e. not an open articular sheet).
STRUCTURES = ("femoral_cartilage", "patellar_cartilage")
#: Energy exponent p, aspect-ratio weight and knee, regulariser delta (fraction of the median
#: corner determinant), rounds of (L-BFGS-B, re-projection), L-BFGS-B iterations per round,
#: per-round step bound (fraction of a node's shortest edge).
POWER = 8.0
AR_WEIGHT = 100.0
AR_KNEE = 7.0
DELTA_FRAC = 1e-3
ROUNDS = 4
MAXITER = 200
TRUST = 0.3
#: True: after a round that is not ``better`` the next one starts from the best
#: mesh so far with half the step bound; False: it goes on from the round's mesh.
RETREAT = False
#: "tangent": boundary nodes move in their targets' tangent spaces and are projected back after
#: each round; "projected": the same steps, projected onto the targets in every evaluation
#: (measured on the sample femoral: as good, 3 x slower).
MODE = "tangent"

_HEX_EDGES = np.ascontiguousarray(HEX_EDGES, dtype=np.int64)  # numba wants int64, contiguous


@njit(cache=True)
def energy_grad(X, el, p, w_ar, ar_knee, delta, G):
    """Energy (module docstring) of nodes X (n, 3) for elements el (m, 8); its gradient with
    respect to X is ADDED to G (n, 3)."""
    E = 0.0
    m = el.shape[0]
    for e in range(m):
        for c in range(8):
            ic = el[e, HEX_CORNERS[c, 0]]
            ia = el[e, HEX_CORNERS[c, 1]]
            ib = el[e, HEX_CORNERS[c, 2]]
            idd = el[e, HEX_CORNERS[c, 3]]
            a0 = X[ia, 0] - X[ic, 0]; a1 = X[ia, 1] - X[ic, 1]; a2 = X[ia, 2] - X[ic, 2]
            b0 = X[ib, 0] - X[ic, 0]; b1 = X[ib, 1] - X[ic, 1]; b2 = X[ib, 2] - X[ic, 2]
            d0 = X[idd, 0] - X[ic, 0]; d1 = X[idd, 1] - X[ic, 1]; d2 = X[idd, 2] - X[ic, 2]
            # cross products: b x d, d x a, a x b (the gradients of det wrt a, b, d)
            bd0 = b1 * d2 - b2 * d1; bd1 = b2 * d0 - b0 * d2; bd2 = b0 * d1 - b1 * d0
            da0 = d1 * a2 - d2 * a1; da1 = d2 * a0 - d0 * a2; da2 = d0 * a1 - d1 * a0
            ab0 = a1 * b2 - a2 * b1; ab1 = a2 * b0 - a0 * b2; ab2 = a0 * b1 - a1 * b0
            det = a0 * bd0 + a1 * bd1 + a2 * bd2
            la2 = a0 * a0 + a1 * a1 + a2 * a2
            lb2 = b0 * b0 + b1 * b1 + b2 * b2
            ld2 = d0 * d0 + d1 * d1 + d2 * d2
            if la2 <= 0.0 or lb2 <= 0.0 or ld2 <= 0.0:
                continue
            N = np.sqrt(la2 * lb2 * ld2)
            s = np.sqrt(det * det + 4.0 * delta * delta)
            h = 0.5 * (det + s)
            q = N / h
            if p == 8.0:  # the default: powers by multiplication
                q2 = q * q; q4 = q2 * q2
                E += q4 * q4
                fq = 8.0 * q4 * q2 * q
            else:
                E += q ** p
                fq = p * q ** (p - 1.0)
            dh = 0.5 * (1.0 + det / s)  # dh / d det
            k = fq * q  # dE/dq * q
            kd = k * dh / h
            ga0 = k * a0 / la2 - kd * bd0; ga1 = k * a1 / la2 - kd * bd1; ga2 = k * a2 / la2 - kd * bd2
            gb0 = k * b0 / lb2 - kd * da0; gb1 = k * b1 / lb2 - kd * da1; gb2 = k * b2 / lb2 - kd * da2
            gd0 = k * d0 / ld2 - kd * ab0; gd1 = k * d1 / ld2 - kd * ab1; gd2 = k * d2 / ld2 - kd * ab2
            G[ia, 0] += ga0; G[ia, 1] += ga1; G[ia, 2] += ga2
            G[ib, 0] += gb0; G[ib, 1] += gb1; G[ib, 2] += gb2
            G[idd, 0] += gd0; G[idd, 1] += gd1; G[idd, 2] += gd2
            G[ic, 0] -= ga0 + gb0 + gd0
            G[ic, 1] -= ga1 + gb1 + gd1
            G[ic, 2] -= ga2 + gb2 + gd2
        if w_ar > 0.0:
            L = np.empty(12)
            U = np.empty((12, 3))
            for k2 in range(12):
                i = el[e, _HEX_EDGES[k2, 0]]; j = el[e, _HEX_EDGES[k2, 1]]
                u0 = X[j, 0] - X[i, 0]; u1 = X[j, 1] - X[i, 1]; u2 = X[j, 2] - X[i, 2]
                ln = np.sqrt(u0 * u0 + u1 * u1 + u2 * u2)
                L[k2] = ln
                if ln > 0.0:
                    U[k2, 0] = u0 / ln; U[k2, 1] = u1 / ln; U[k2, 2] = u2 / ln
                else:
                    U[k2, 0] = 0.0; U[k2, 1] = 0.0; U[k2, 2] = 0.0
            lmax = 0.0; lmin = np.inf
            for k2 in range(12):
                lmax = max(lmax, L[k2]); lmin = min(lmin, L[k2])
            if lmin > 0.0 and lmax <= ar_knee * lmin:
                continue  # no pair above the knee
            for k2 in range(12):
                for j2 in range(12):
                    if j2 == k2 or L[j2] <= 0.0:
                        continue
                    r = L[k2] / L[j2]
                    ex = r - ar_knee
                    if ex <= 0.0:
                        continue
                    E += w_ar * ex * ex
                    f = 2.0 * w_ar * ex
                    gk = f / L[j2]            # dE / dl_k
                    gj = -f * r / L[j2]       # dE / dl_j
                    for t in range(3):
                        G[el[e, _HEX_EDGES[k2, 1]], t] += gk * U[k2, t]
                        G[el[e, _HEX_EDGES[k2, 0]], t] -= gk * U[k2, t]
                        G[el[e, _HEX_EDGES[j2, 1]], t] += gj * U[j2, t]
                        G[el[e, _HEX_EDGES[j2, 0]], t] -= gj * U[j2, t]
    return E


def energy(X, elements, p=POWER, w_ar=AR_WEIGHT, ar_knee=AR_KNEE, delta=0.0):
    """(energy, gradient (n, 3)) of nodes X; see the module docstring."""
    X = np.ascontiguousarray(X, dtype=float)
    G = np.zeros_like(X)
    E = energy_grad(X, np.ascontiguousarray(elements, dtype=np.int64), float(p), float(w_ar),
                    float(ar_knee), float(delta), G)
    return E, G


def _corner_dets(X, el):
    x = X[el]
    c = x[:, HEX_CORNERS]
    a = c[:, :, 1] - c[:, :, 0]; b = c[:, :, 2] - c[:, :, 0]; d = c[:, :, 3] - c[:, :, 0]
    return np.einsum("mki,mki->mk", a, np.cross(b, d))


def better(key, than) -> bool:
    """Whether a mesh with ``result_key`` key is better than one with key ``than``: fewer
    inverted elements, else (equal) not beyond the distance gate where the other is, else fewer
    element targets unmet, else (all three equal) none of worst SJ, aspect-ratio excess and 1st
    percentile worse and one of them better (a trade between them is not taken: a round that
    raised the worst SJ of the sample patellar by 0.006 took its AR from 60 to 425)."""
    if tuple(key[:3]) != tuple(than[:3]):
        return tuple(key[:3]) < tuple(than[:3])
    rest, orest = key[3:], than[3:]
    return all(a <= b for a, b in zip(rest, orest)) and tuple(rest) != tuple(orest)


def max_face_distance(X, faces) -> float:
    """Largest distance [mm] of the 3 x 3 bilinear samples of the quads to their surfaces;
    faces: [(quads (k, 4), Surface)]."""
    from kneeprep.geometry.morph import _quad_samples
    d = 0.0
    for quads, surf in faces:
        if len(quads):
            d = max(d, float(surf.closest(_quad_samples(X, quads))[1].max()))
    return d


def result_key(X, elements, ar_max: float = 10.0, sj_min: float = 0.3, sj_p1: float = 0.5,
               distance: float | None = None, dist_cap: float = np.inf, volume=None) -> tuple:
    """Ranking key of a mesh, smaller is better: (inverted elements, 1 if the boundary is
    farther than dist_cap from its surfaces (``max_face_distance``) else 0, element targets unmet
    (worst scaled Jacobian >= sj_min, its 1st percentile >= sj_p1, aspect ratio <= ar_max),
    -worst corner scaled Jacobian, worst aspect ratio above ar_max (0 if none), -1st percentile
    scaled Jacobian).  distance: the mesh's largest boundary distance (``max_face_distance``),
    or None (no distance term: always 0).  volume: None or (target volume mm^3,
    largest relative volume error): a mesh beyond it counts as beyond the distance gate."""
    from kneeprep.geometry.quality import hex_quality
    q = hex_quality(X, elements)
    sj = q["scaled_jacobian"]
    p1 = float(np.quantile(sj, 0.01))
    unmet = int(sj.min() < sj_min) + int(p1 < sj_p1) + int(q["aspect_ratio"].max() > ar_max)
    far = 0 if distance is None else int(distance > dist_cap)
    if volume is not None:
        far = max(far, int(abs(q["volume"].sum() / volume[0] - 1.0) > volume[1]))
    return (int((q["jacobian"] <= 0).sum()), far, unmet, -round(float(sj.min()), 6),
            round(max(float(q["aspect_ratio"].max()) - ar_max, 0.0), 6),
            -round(p1, 6))


def _tangent_bases(X, proj, eps: float = 1e-3):
    """(T, gid, fns): (n, 3, 3) per-node bases T (the identity for free nodes, an orthonormal
    basis of the projector's tangent space in the first columns for boundary nodes, zeros for
    fixed nodes and for the inner nodes of coupled columns); (n,) gid, the index in fns of each
    projected node's closest-point function (-1 free or fixed, -2 a group without a function,
    -3 an inner node of a coupled column); fns, the groups' closest-point functions."""
    n = len(X)
    T = np.zeros((n, 3, 3))
    gid = -np.ones(n, np.int64)
    fns = []
    eye = np.eye(3)
    for idx, fn in proj.groups.values():
        idx = np.asarray(idx, np.int64)
        if not len(idx):
            continue
        if fn is None:
            gid[idx] = -2
            continue
        gid[idx] = len(fns); fns.append(fn)
        Uu, S, _ = np.linalg.svd(projector_jacobian(fn, X[idx], eps))
        keep = S > 0.5
        T[idx] = Uu * keep[:, None, :]
    coupled = getattr(proj, "coupled", None)
    fixed = np.asarray(getattr(proj, "fixed", np.zeros(n, bool)), bool)
    free = (gid == -1) & ~fixed
    if coupled is not None and coupled.shape[1] > 2:
        inner = coupled[:, 1:-1].ravel()
        free[inner] = False
        gid[inner] = -3
    T[free] = eye
    return T, gid, fns


def optimize(X, elements, proj, p: float | None = None, w_ar: float | None = None,
             ar_knee: float | None = None, rounds: int | None = None,
             maxiter: int | None = None, trust: float | None = None, ar_max: float = 10.0,
             sj_min: float = 0.3, sj_p1: float = 0.5, faces=None, dist_max: float = 0.5,
             far_gate: float = 2.0, dist_slack: float = 0.0, volume_target=None,
             volume_error: float = 0.02, only_if_unmet: bool = False, polish=None,
             distance_as_target: bool = False):
    """Minimise the energy over the nodes (module docstring).

    Parameters
    ----------
    X : (n, 3) float, mm; elements : (m, 8) int (C3D8 order).
    proj : the morph's projector: ``groups`` {name: (node indices, closest-point function or
        None)}, ``fixed`` (n,) bool, optional ``coupled`` (c, L) node columns whose inner nodes
        lie on the straight line between the column's ends and ``post`` (X -> X, run after each
        projection).
    p, w_ar, ar_knee, rounds, maxiter, trust : energy and solver settings (None: the module
        constants POWER, AR_WEIGHT, AR_KNEE, ROUNDS, MAXITER, TRUST).
    ar_max, sj_min, sj_p1 : the element targets ``result_key`` counts.
    faces : [(quads, Surface)] the boundary faces and the surfaces they are measured against,
        or None (no distance check).
    dist_max, far_gate, dist_slack : a round is not kept if its boundary lies farther than
        max(far_gate x dist_max, the input's largest distance + dist_slack) from its surfaces.
    volume_target, volume_error : None, or the target's volume [mm^3]: a round is not kept if
        its volume error exceeds max(volume_error, the input's).
    only_if_unmet : the final pass: nothing is done when the input has no inverted element and
        meets the targets the rank counts (info ``skipped``), and the rounds stop once every
        one of them is met (info ``stopped``).
    distance_as_target : the rank (``result_key``) also counts the largest boundary distance
        within dist_max as a target and appends its excess over dist_max to the figures no
        round may trade (the morph passes ``FINAL_ON_DISTANCE`` for the final pass; needs
        ``faces``).
    polish : None, or a function X -> X run on each round's mesh after its projection (the
        morph passes its face fit and worst-sample refinement: the tangent moves leave the
        boundary nodes with the offsets the face fit had chosen for the old layout); the
        polished mesh is ranked too and the better of the two (``better``) stands for the
        round (info ``polished``: which rounds took it).

    Returns
    -------
    X : (n, 3) the best of the input and the rounds (``better`` on their ``result_key``; never
        worse than the input by it).
    info : dict with ``key_before``, ``key_after``, ``kept`` (the round taken, 0 = the input),
        ``distance_cap_mm`` and per round the energies, iterations, key and largest boundary
        distance.
    """
    from threadpoolctl import threadpool_limits
    # one BLAS thread (L-BFGS-B's vector operations): the same result in a mesh worker (limited
    # to one thread) and in the caller, and no two workers' threads fighting over the cores
    with threadpool_limits(limits=1):
        return _optimize(X, elements, proj, p, w_ar, ar_knee, rounds, maxiter, trust, ar_max,
                         sj_min, sj_p1, faces, dist_max, far_gate, dist_slack, volume_target,
                         volume_error, only_if_unmet, polish, distance_as_target)


def _optimize(X, elements, proj, p, w_ar, ar_knee, rounds, maxiter, trust, ar_max, sj_min,
              sj_p1, faces, dist_max, far_gate, dist_slack, volume_target, volume_error,
              only_if_unmet, polish=None, distance_as_target=False):
    from scipy.optimize import minimize
    p = POWER if p is None else p
    w_ar = AR_WEIGHT if w_ar is None else w_ar
    ar_knee = AR_KNEE if ar_knee is None else ar_knee
    rounds = ROUNDS if rounds is None else rounds
    maxiter = MAXITER if maxiter is None else maxiter
    trust = TRUST if trust is None else trust
    el = np.ascontiguousarray(elements, dtype=np.int64)
    X = np.array(X, dtype=float)
    n = len(X)
    coupled = getattr(proj, "coupled", None)
    post = getattr(proj, "post", None)
    lin = None
    if coupled is not None and coupled.shape[1] > 2:
        nl = coupled.shape[1] - 1
        lin = (coupled, (np.arange(1, nl) / nl))
    # a round may not take the boundary farther off than max(far_gate x dist_max, the input's
    # largest distance + dist_slack): with far_gate 2 (the first pass) that is the gate beyond
    # which the later refinements (face_fit_max) skip a mesh
    d0 = None if faces is None else max_face_distance(X, faces)
    cap = np.inf if faces is None else max(far_gate * dist_max, d0 + dist_slack) + 1e-9
    vol = None
    if volume_target is not None:
        from kneeprep.geometry.quality import hex_volumes
        e0 = abs(float(hex_volumes(X, el).sum()) / volume_target - 1.0)
        vol = (float(volume_target), max(volume_error, e0) + 1e-12)
    def rk(Y, d):
        k = result_key(Y, el, ar_max, sj_min, sj_p1, d, cap, vol)
        if distance_as_target and d is not None:  # the distance as a target
            k = k[:2] + (k[2] + int(d > dist_max),) + k[3:] + (round(max(d - dist_max, 0.0), 6),)
        return k
    key0 = rk(X, d0)
    info = dict(key_before=list(key0), distance_cap_mm=float(cap), rounds=[], kept=0)
    best_key, best_X = key0, X.copy()
    if only_if_unmet and key0[0] == 0 and key0[2] == 0:
        info.update(skipped="no target unmet", key_after=list(key0))
        return best_X, info
    # the mesh's edges (node pairs), for the per-node step bound
    e = np.concatenate([el[:, _HEX_EDGES[:, 0]].ravel()[:, None],
                        el[:, _HEX_EDGES[:, 1]].ravel()[:, None]], axis=1)
    for r in range(rounds):
        T, gid, fns = _tangent_bases(X, proj)
        sel_of = {k: np.flatnonzero(gid == k) for k in range(len(fns))}
        # each projected node keeps its present offset from its target (the steps before
        # leave some nodes off it on purpose, e.g. the deep face past the bone's end)
        off = {k: X[sel_of[k]] - fn(X[sel_of[k]])[0] for k, fn in enumerate(fns)}
        act = np.flatnonzero(np.abs(T).sum(axis=(1, 2)) > 0)
        Ta = T[act]
        # per-node step bound: trust x shortest incident edge
        le = np.linalg.norm(X[e[:, 0]] - X[e[:, 1]], axis=1)
        short = np.full(n, np.inf)
        np.minimum.at(short, e[:, 0], le); np.minimum.at(short, e[:, 1], le)
        bound = trust * short[act]
        dets = _corner_dets(X, el)
        delta = DELTA_FRAC * float(np.median(np.abs(dets)))
        X0 = X.copy()

        def assemble(u):
            Y = X0.copy()
            Y[act] += np.einsum("kij,kj->ki", Ta, u.reshape(-1, 3))
            if MODE == "projected":  # every evaluation on the targets (gradient: tangential)
                for k, fn in enumerate(fns):
                    sel = sel_of[k]
                    Y[sel] = fn(Y[sel])[0] + off[k]
            if lin is not None:
                cc, fr = lin
                Y[cc[:, 1:-1]] = Y[cc[:, :1]] + fr[None, :, None] * (Y[cc[:, -1:]] - Y[cc[:, :1]])
            return Y

        def fun(u):
            Y = assemble(u)
            E, G = energy(Y, el, p, w_ar, ar_knee, delta)
            if lin is not None:  # inner column nodes: chain rule onto the two ends
                cc, fr = lin
                gi = G[cc[:, 1:-1]]  # (c, L-2, 3)
                np.add.at(G, cc[:, 0], ((1 - fr)[None, :, None] * gi).sum(1))
                np.add.at(G, cc[:, -1], (fr[None, :, None] * gi).sum(1))
            gu = np.einsum("kij,ki->kj", Ta, G[act])
            return E, gu.ravel()
        u0 = np.zeros(3 * len(act))
        e_start = float(fun(u0)[0])
        bnds = np.repeat(bound, 3)
        res = minimize(fun, u0, jac=True, method="L-BFGS-B",
                       bounds=list(zip(-bnds, bnds)), options=dict(maxiter=maxiter))
        Y = assemble(res.x)
        for k, fn in enumerate(fns):
            Y[sel_of[k]] = fn(Y[sel_of[k]])[0] + off[k]
        if post is not None:
            Y = post(Y)
        dY = None if faces is None else max_face_distance(Y, faces)
        key = rk(Y, dY)
        rinfo = dict(energy_start=e_start, energy_end=float(res.fun),
                     iterations=int(res.nit), key=list(key), max_distance_mm=dY)
        if polish is not None:
            tp = time.perf_counter()
            Yp = polish(Y)
            rinfo["polish_s"] = time.perf_counter() - tp
            dP = None if faces is None else max_face_distance(Yp, faces)
            keyp = rk(Yp, dP)
            rinfo.update(key_polished=list(keyp), max_distance_polished_mm=dP)
            if better(keyp, key):
                Y, key = Yp, keyp
                rinfo["polished"] = True
        info["rounds"].append(rinfo)
        if better(key, best_key):
            best_key, best_X = key, Y.copy()
            info["kept"] = r + 1
            X = Y
        elif RETREAT:  # the next round from the best mesh so far, with half the step bound
            X = best_X.copy()
            trust = 0.5 * trust
        else:
            X = Y
        if only_if_unmet and best_key[0] == 0 and best_key[1] == 0 and best_key[2] == 0:
            info["stopped"] = "every target met"  # what the pass is for; no further rounds
            break
    info["key_after"] = list(best_key)
    return best_X, info

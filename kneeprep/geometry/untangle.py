"""Untangling of hex8 meshes: node moves that make every corner Jacobian positive.

Objective (after Knupp 2001, "Hexahedral and tetrahedral mesh untangling", Eng. Comput. 17:
261-268): for every element corner c with corner determinant alpha_c = det[x_a - x_c, x_b - x_c,
x_d - x_c] (mm^3, the ``jacobian`` of kneeprep.geometry.quality.hex_quality before the min)
and a small target beta_e > 0 of its element,

    F = sum_c max(0, beta_e - alpha_c)^2

(the squared form of Knupp's ``|beta - alpha| - (beta - alpha)``: zero once every corner is above
beta, convex and piecewise quadratic in each single node because alpha_c is affine in each node's
position).  The nodes of elements with a corner below beta are moved one independent set at a
time (no two nodes of one set share an element, so each node's move is evaluated exactly): a few
active-set Newton steps on its own objective, limited to a fraction of its shortest edge,
restricted for boundary nodes to the tangent space of their target (numerical Jacobian of the
projection) and re-projected onto the target afterwards; a move is kept only if the node's
objective decreases (else half and quarter steps are tried).  Nothing is collapsed or deleted:
elements that stay inverted are counted in the returned info and reported by the caller.
"""
from __future__ import annotations

import numpy as np
from numba import njit

#: (c, a, b, d) per corner: det[x_a - x_c, x_b - x_c, x_d - x_c] > 0 for a valid element
#: (same order as kneeprep.geometry.quality.HEX_CORNERS).
HEX_CORNERS = np.array([[0, 1, 3, 4], [1, 2, 0, 5], [2, 3, 1, 6], [3, 0, 2, 7],
                        [4, 7, 5, 0], [5, 4, 6, 1], [6, 5, 7, 2], [7, 6, 4, 3]], np.int64)


@njit(cache=True)
def _corner_edges(X, el, e, c):
    """The three edge vectors a, b, d [mm] from corner c of element e (HEX_CORNERS order), as
    nine scalars a0, a1, a2, b0, b1, b2, d0, d1, d2; their triple product is the corner Jacobian."""
    ic = el[e, HEX_CORNERS[c, 0]]
    ia = el[e, HEX_CORNERS[c, 1]]
    ib = el[e, HEX_CORNERS[c, 2]]
    idd = el[e, HEX_CORNERS[c, 3]]
    return (X[ia, 0] - X[ic, 0], X[ia, 1] - X[ic, 1], X[ia, 2] - X[ic, 2],
            X[ib, 0] - X[ic, 0], X[ib, 1] - X[ic, 1], X[ib, 2] - X[ic, 2],
            X[idd, 0] - X[ic, 0], X[idd, 1] - X[ic, 1], X[idd, 2] - X[ic, 2])


@njit(cache=True)
def _corner_dets(X, el):
    """(m, 8) corner determinants [mm^3]."""
    m = el.shape[0]
    out = np.empty((m, 8))
    for e in range(m):
        for c in range(8):
            a0, a1, a2, b0, b1, b2, d0, d1, d2 = _corner_edges(X, el, e, c)
            out[e, c] = (a0 * (b1 * d2 - b2 * d1) + a1 * (b2 * d0 - b0 * d2)
                         + a2 * (b0 * d1 - b1 * d0))
    return out


@njit(cache=True)
def _penalty(X, el, beta):
    """(m,) element penalty sum_c max(0, beta_e - alpha_c)^2."""
    det = _corner_dets(X, el)
    out = np.zeros(el.shape[0])
    for e in range(el.shape[0]):
        s = 0.0
        for c in range(8):
            r = beta[e] - det[e, c]
            if r > 0.0:
                s += r * r
        out[e] = s
    return out


@njit(cache=True)
def _n_bad(X, el):
    """(m,) number of corners with a non-positive determinant per element."""
    det = _corner_dets(X, el)
    out = np.zeros(el.shape[0], np.int64)
    for e in range(el.shape[0]):
        for c in range(8):
            if det[e, c] <= 0.0:
                out[e] += 1
    return out


@njit(cache=True)
def _cross(u0, u1, u2, v0, v1, v2):
    return u1 * v2 - u2 * v1, u2 * v0 - u0 * v2, u0 * v1 - u1 * v0


@njit(cache=True)
def _newton_steps(X, el, beta, nodes, nel, P, hmax, n_active=4):
    """Step (k, 3) for each node of ``nodes`` minimising its own penalty (others fixed).

    nel (n, kmax) incident elements (-1 padded); P (k, 3, 3) tangent projector of each node
    (identity for a free node); hmax (k,) largest step length [mm]."""
    k = nodes.shape[0]
    out = np.zeros((k, 3))
    G = np.empty((64, 3)); A = np.empty(64); B = np.empty(64)
    for r in range(k):
        i = nodes[r]
        ng = 0
        for q in range(nel.shape[1]):
            e = nel[i, q]
            if e < 0:
                break
            for c in range(8):
                loc = -1
                for s in range(4):
                    if el[e, HEX_CORNERS[c, s]] == i:
                        loc = s
                if loc < 0 or ng >= 64:
                    continue
                a0, a1, a2, b0, b1, b2, d0, d1, d2 = _corner_edges(X, el, e, c)
                ga = _cross(b0, b1, b2, d0, d1, d2)
                gb = _cross(d0, d1, d2, a0, a1, a2)
                gd = _cross(a0, a1, a2, b0, b1, b2)
                alpha = a0 * ga[0] + a1 * ga[1] + a2 * ga[2]
                if loc == 1:
                    g = ga
                elif loc == 2:
                    g = gb
                elif loc == 3:
                    g = gd
                else:
                    g = (-(ga[0] + gb[0] + gd[0]), -(ga[1] + gb[1] + gd[1]),
                         -(ga[2] + gb[2] + gd[2]))
                # the gradient restricted to the node's admissible directions: P^T g
                G[ng, 0] = P[r, 0, 0] * g[0] + P[r, 1, 0] * g[1] + P[r, 2, 0] * g[2]
                G[ng, 1] = P[r, 0, 1] * g[0] + P[r, 1, 1] * g[1] + P[r, 2, 1] * g[2]
                G[ng, 2] = P[r, 0, 2] * g[0] + P[r, 1, 2] * g[1] + P[r, 2, 2] * g[2]
                A[ng] = alpha; B[ng] = beta[e]
                ng += 1
        u = np.zeros(3)
        for _it in range(n_active):
            H = np.zeros((3, 3)); rhs = np.zeros(3)
            na = 0
            for j in range(ng):
                val = A[j] + G[j, 0] * u[0] + G[j, 1] * u[1] + G[j, 2] * u[2]
                if val < B[j]:
                    na += 1
                    res = B[j] - A[j]
                    for p in range(3):
                        rhs[p] += res * G[j, p]
                        for q2 in range(3):
                            H[p, q2] += G[j, p] * G[j, q2]
            if na == 0:
                break
            tr = H[0, 0] + H[1, 1] + H[2, 2]
            mu = 1e-3 * tr + 1e-300
            for p in range(3):
                H[p, p] += mu
            u = np.linalg.solve(H, rhs)
        dx = np.zeros(3)
        for p in range(3):
            dx[p] = P[r, p, 0] * u[0] + P[r, p, 1] * u[1] + P[r, p, 2] * u[2]
        ln = np.sqrt(dx[0] ** 2 + dx[1] ** 2 + dx[2] ** 2)
        if ln > hmax[r]:
            dx *= hmax[r] / ln
        out[r] = dx
    return out


@njit(cache=True)
def _greedy_sets(cand, foot, n_el):
    """Colour of each candidate node: greedy, no two nodes of a colour share a footprint
    element.  foot (k, f) footprint elements per candidate (-1 padded)."""
    colour = -np.ones(cand.shape[0], np.int64)
    used = np.zeros(n_el, np.int64)  # bit mask of colours present in each element
    for r in range(cand.shape[0]):
        mask = 0
        for q in range(foot.shape[1]):
            e = foot[r, q]
            if e >= 0:
                mask |= used[e]
        c = 0
        while (mask >> c) & 1 and c < 62:
            c += 1
        colour[r] = c
        for q in range(foot.shape[1]):
            e = foot[r, q]
            if e >= 0:
                used[e] |= (1 << c)
    return colour


def _padded_lists(rows, cols, n):
    """rows -> list of cols as a (-1 padded) (n, kmax) array."""
    order = np.lexsort((cols, rows))
    rows = rows[order]; cols = cols[order]
    cnt = np.bincount(rows, minlength=n)
    kmax = max(1, int(cnt.max()))
    out = -np.ones((n, kmax), np.int64)
    start = np.r_[0, np.cumsum(cnt)[:-1]]
    out[rows, np.arange(len(rows)) - start[rows]] = cols
    return out


def footprints(el, n, coupled=None):
    """(n, k) elements whose shape a node's move changes (-1 padded): its own elements and, for
    an end of a ``coupled`` column (inner nodes follow the ends), those of the column's inner
    nodes."""
    el = np.asarray(el, np.int64)
    m = len(el)
    nel = _padded_lists(el.ravel(), np.repeat(np.arange(m), 8), n)
    foot_rows = [el.ravel()]; foot_cols = [np.repeat(np.arange(m), 8)]
    if coupled is not None and coupled.shape[1] > 2:
        inner = coupled[:, 1:-1]
        for end in (coupled[:, 0], coupled[:, -1]):
            for j in range(inner.shape[1]):
                e = nel[inner[:, j]]
                rr = np.repeat(end, e.shape[1]); cc = e.ravel()
                ok = cc >= 0
                foot_rows.append(rr[ok]); foot_cols.append(cc[ok])
    fr = np.concatenate(foot_rows); fc = np.concatenate(foot_cols)
    key = np.unique(fr * m + fc)
    return _padded_lists(key // m, key % m, n)


def projector_jacobian(fn, p0: np.ndarray, eps: float = 1e-3) -> np.ndarray:
    """(k, 3, 3) forward-difference Jacobians of the closest-point function ``fn`` (p (k, 3) ->
    (closest points (k, 3), ...)) at the points p0, step ``eps`` mm: the projector onto the
    tangent space of the target where it is smooth."""
    eye = np.eye(3)
    base = fn(p0)[0]
    J = np.empty((len(p0), 3, 3))
    for d in range(3):
        J[:, :, d] = (fn(p0 + eps * eye[d])[0] - base) / eps
    return J


def untangle(X, elements, groups, fixed=None, coupled=None, post=None, n_sweeps: int = 40,
             beta_frac: float = 0.05, step_frac: float = 0.3, eps: float = 1e-3):
    """Remove negative corner Jacobians by moving nodes (see the module docstring).

    Parameters
    ----------
    X : (n, 3) float, mm
        Node coordinates.
    elements : (m, 8) int, C3D8 order.
    groups : dict name -> (node indices (k,), projector or None)
        Boundary node groups; projector(p (k, 3)) -> (closest points (k, 3), ...).  A group
        with projector None is not moved (its nodes are set by ``post``).
    fixed : (n,) bool or None
        Nodes never moved (in addition to the groups without projector).
    coupled : (c, L) int or None
        Node columns whose inner nodes (``coupled[:, 1:-1]``) follow the two ends through
        ``post``; an end node's move is evaluated over the elements of its whole column.
    post : callable X -> X or None
        Run after every move (e.g. re-layering the inner nodes of rim columns).
    n_sweeps : int
        Largest number of sweeps over all independent sets.
    beta_frac : float
        beta_e = beta_frac x (mean edge lengths along the three element directions, multiplied).
    step_frac : float
        Largest move per step as a fraction of the node's shortest incident edge.
    eps : float
        Finite-difference step [mm] for the projectors' tangent spaces.

    Returns
    -------
    X : (n, 3) float
        Moved nodes (boundary nodes on their targets).
    info : dict
        ``n_inverted_before``, ``n_inverted_after`` (elements with a corner determinant <= 0),
        ``sweeps``, ``moves`` (accepted node moves).
    """
    X = np.array(X, dtype=float)
    X0 = X.copy()
    el = np.ascontiguousarray(elements, dtype=np.int64)
    n, m = len(X), len(el)
    x = X[el]
    l1 = np.linalg.norm(x[:, [1, 2, 5, 6]] - x[:, [0, 3, 4, 7]], axis=2).mean(1)
    l2 = np.linalg.norm(x[:, [3, 2, 6, 7]] - x[:, [0, 1, 5, 4]], axis=2).mean(1)
    l3 = np.linalg.norm(x[:, 4:] - x[:, :4], axis=2).mean(1)
    beta = beta_frac * l1 * l2 * l3
    det = _corner_dets(X, el)
    n_inv0 = int((det.min(1) <= 0).sum())
    info = dict(n_inverted_before=n_inv0, n_inverted_after=n_inv0, sweeps=0, moves=0)
    if not (det < beta[:, None]).any():
        return X, info
    nel = _padded_lists(el.ravel(), np.repeat(np.arange(m), 8), n)
    gid = -np.ones(n, np.int64)
    fns = []
    for idx, fn in groups.values():
        idx = np.asarray(idx, np.int64)
        if len(idx) == 0:
            continue
        if fn is None:
            gid[idx] = -2
        else:
            gid[idx] = len(fns); fns.append(fn)
    movable = gid != -2
    if fixed is not None:
        movable &= ~np.asarray(fixed, bool) | (gid >= 0)
    if coupled is not None and coupled.shape[1] > 2:
        movable[coupled[:, 1:-1].ravel()] = False
    foot = footprints(el, n, coupled)
    eye = np.eye(3)
    for sweep in range(n_sweeps):
        pen = _penalty(X, el, beta)
        bad = pen > 0
        if not bad.any():
            break
        info["sweeps"] = sweep + 1
        cand = np.unique(el[bad].ravel())
        cand = cand[movable[cand]]
        if len(cand) == 0:
            break
        colour = _greedy_sets(cand, foot[cand], m)
        moved = 0
        for c in range(int(colour.max()) + 1):
            nodes = cand[colour == c]
            g = gid[nodes]
            P = np.broadcast_to(eye, (len(nodes), 3, 3)).copy()
            for k in np.unique(g[g >= 0]):
                sel = np.flatnonzero(g == k)
                P[sel] = projector_jacobian(fns[k], X[nodes[sel]], eps)
            e_in = nel[nodes]
            x0 = X[nodes]
            # shortest incident edge of each node
            nb = el[np.maximum(e_in, 0)]  # (k, kmax, 8)
            dl = np.linalg.norm(X[nb] - x0[:, None, None], axis=3)
            # mean length of the node's edges (the 3 edge neighbours in each element)
            ok_e = (e_in >= 0)[..., None] & (dl > 0)
            dl = np.where(ok_e, dl, 0.0).sum(axis=(1, 2)) / np.maximum(ok_e.sum(axis=(1, 2)), 1)
            step = _newton_steps(X, el, beta, nodes, nel, P, step_frac * dl)
            fp = foot[nodes]
            fpi = np.maximum(fp, 0)
            used_el = np.unique(fp[fp >= 0])
            pen_all = np.zeros(m)
            pen_all[used_el] = _penalty(X, el[used_el], beta[used_el])
            f_old = np.where(fp >= 0, pen_all[fpi], 0.0).sum(1)
            nb_all = np.zeros(m, np.int64)
            nb_all[used_el] = _n_bad(X, el[used_el])
            b_old = np.where(fp >= 0, nb_all[fpi], 0).sum(1)
            todo = np.ones(len(nodes), bool)
            for frac in (1.0, 0.5, 0.25):
                if not todo.any():
                    break
                Y = X[nodes] + frac * step
                for k in np.unique(g[g >= 0]):
                    sel = g == k
                    Y[sel] = fns[k](Y[sel])[0]
                Xt = X.copy()
                Xt[nodes[todo]] = Y[todo]
                if post is not None:
                    Xt = post(Xt)
                pen_t = np.zeros(m)
                pen_t[used_el] = _penalty(Xt, el[used_el], beta[used_el])
                f_new = np.where(fp >= 0, pen_t[fpi], 0.0).sum(1)
                nb_t = np.zeros(m, np.int64)
                nb_t[used_el] = _n_bad(Xt, el[used_el])
                b_new = np.where(fp >= 0, nb_t[fpi], 0).sum(1)
                # lower penalty and no more inverted corners around the node
                ok = todo & (f_new < f_old * (1 - 1e-6)) & (b_new <= b_old)
                X[nodes[ok]] = Y[ok]
                todo &= ~ok
                moved += int(ok.sum())
            if post is not None:
                X = post(X)
        info["moves"] += moved
        if moved == 0:
            break
    n_inv = int((_corner_dets(X, el).min(1) <= 0).sum())
    if n_inv > n_inv0:  # never hand back a mesh with more inverted elements
        X = np.array(X0)
        n_inv = n_inv0
        info["reverted"] = True
    info["n_inverted_after"] = n_inv
    return X, info


@njit(cache=True)
def corner_sj_min(X, el):
    """(m,) minimum corner scaled Jacobian det / (|a| |b| |d|) per element (same values as
    kneeprep.geometry.templates.hex_corner_jacobians(...).min(1), compiled)."""
    m = el.shape[0]
    out = np.empty(m)
    for e in range(m):
        best = np.inf
        for c in range(8):
            a0, a1, a2, b0, b1, b2, d0, d1, d2 = _corner_edges(X, el, e, c)
            det = (a0 * (b1 * d2 - b2 * d1) + a1 * (b2 * d0 - b0 * d2)
                   + a2 * (b0 * d1 - b1 * d0))
            ln = (np.sqrt(a0 * a0 + a1 * a1 + a2 * a2) * np.sqrt(b0 * b0 + b1 * b1 + b2 * b2)
                  * np.sqrt(d0 * d0 + d1 * d1 + d2 * d2))
            v = det / max(ln, 1e-300)
            if v < best:
                best = v
        out[e] = best
    return out


_EDGES = np.array([[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4],
                   [0, 4], [1, 5], [2, 6], [3, 7]], np.int64)


@njit(cache=True)
def element_score(X, el, ar_scale):
    """(m,) min(min corner scaled Jacobian, ar_scale / aspect ratio) per element."""
    sj = corner_sj_min(X, el)
    for e in range(el.shape[0]):
        lmax = 0.0; lmin = np.inf
        for k in range(12):
            i = el[e, _EDGES[k, 0]]; j = el[e, _EDGES[k, 1]]
            l = np.sqrt((X[i, 0] - X[j, 0]) ** 2 + (X[i, 1] - X[j, 1]) ** 2
                        + (X[i, 2] - X[j, 2]) ** 2)
            lmax = max(lmax, l); lmin = min(lmin, l)
        r = ar_scale * max(lmin, 1e-12) / lmax if lmax > 0 else 0.0
        if r < sj[e]:
            sj[e] = r
    return sj

"""Disk parametrisation of open sheets, used to place a template's face on an open target sheet.

Both the target sheet (triangles) and the template face (quads, already roughly registered to
the sheet) are mapped to the unit disk by a discrete harmonic map (cotangent weights clamped
positive, so by Tutte/Floater's theorem the map of a disk-like mesh onto a convex boundary is
one-to-one; Floater 1997, Comput. Aided Geom. Des. 14:231-250), with the same boundary
correspondence: points of the template rim are matched to the sheet's boundary loop by
arc length between anchor points (rim nodes whose closest loop points keep the cyclic order).
Each template node then takes the 3D point of the sheet at its disk position (barycentric
interpolation in the sheet's disk triangulation), so the face lands on the sheet exactly and its
rim on the sheet's boundary, without the folds a closest-point projection makes where the
sheet and the template differ in shape (femoral notch, trochlea).
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree


def _loops_from_edges(e: np.ndarray) -> list[np.ndarray]:
    """Ordered vertex loops of a set of boundary edges (k, 2) (each vertex in two edges)."""
    nb: dict[int, list[int]] = {}
    for a, b in e:
        nb.setdefault(int(a), []).append(int(b)); nb.setdefault(int(b), []).append(int(a))
    seen: set[int] = set()
    loops = []
    for start in nb:
        if start in seen:
            continue
        loop = [start]; seen.add(start); prev = None; cur = start
        while True:
            nxt = [v for v in nb[cur] if v != prev and (v not in seen or v == start)]
            if not nxt or nxt[0] == start:
                break
            prev, cur = cur, nxt[0]
            loop.append(cur); seen.add(cur)
        loops.append(np.array(loop, np.int64))
    return loops


def boundary_loop(faces: np.ndarray, vertices: np.ndarray) -> np.ndarray:
    """Ordered vertex indices of the longest boundary loop of a polygon mesh (faces (m, k))."""
    k = faces.shape[1]
    e = np.concatenate([faces[:, [i, (i + 1) % k]] for i in range(k)])
    key = np.sort(e, axis=1)
    u, c = np.unique(key, axis=0, return_counts=True)
    loops = _loops_from_edges(u[c == 1])
    if not loops:
        raise ValueError("mesh has no boundary")

    def length(lp):
        return np.linalg.norm(vertices[np.roll(lp, -1)] - vertices[lp], axis=1).sum()
    return max(loops, key=length)


def fill_holes_fan(v: np.ndarray, f: np.ndarray):
    """Close every boundary loop but the longest with a fan of triangles around a new vertex at
    the loop's centroid (so the sheet is a disk for the parametrisation).  Returns
    (vertices, faces, number of holes closed)."""
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    key = np.sort(e, axis=1)
    u, c = np.unique(key, axis=0, return_counts=True)
    loops = _loops_from_edges(u[c == 1])
    if len(loops) <= 1:
        return v, f, 0
    length = [np.linalg.norm(v[np.roll(lp, -1)] - v[lp], axis=1).sum() for lp in loops]
    outer = int(np.argmax(length))
    # directed boundary edges (as they appear in the faces) give the fan its orientation
    directed = {(int(a), int(b)) for a, b in e}
    V = [v]; F = [f]; n = len(v)
    for i, lp in enumerate(loops):
        if i == outer or len(lp) < 3:
            continue
        nxt = np.roll(lp, -1)
        # a boundary edge a->b used by a face: the fan uses b->a
        fwd = (int(lp[0]), int(nxt[0])) in directed
        V.append(v[lp].mean(0, keepdims=True))
        fan = np.column_stack([nxt, lp, np.full(len(lp), n)]) if fwd else \
            np.column_stack([lp, nxt, np.full(len(lp), n)])
        F.append(fan); n += 1
    return np.concatenate(V), np.concatenate(F), len(V) - 1


def cotan_laplacian(v: np.ndarray, f: np.ndarray, floor: float = 1e-3) -> sp.csr_matrix:
    """Symmetric weights (n, n) of the cotangent Laplacian, each clamped to >= ``floor`` x the
    mean weight (positive weights keep the harmonic map one-to-one)."""
    n = len(v)
    rows, cols, w = [], [], []
    for i in range(3):
        a, b, c = f[:, i], f[:, (i + 1) % 3], f[:, (i + 2) % 3]
        u1 = v[b] - v[a]; u2 = v[c] - v[a]
        cot = (u1 * u2).sum(1) / np.maximum(np.linalg.norm(np.cross(u1, u2), axis=1), 1e-300)
        rows += [b, c]; cols += [c, b]; w += [0.5 * cot, 0.5 * cot]
    W = sp.coo_matrix((np.concatenate(w), (np.concatenate(rows), np.concatenate(cols))),
                      shape=(n, n)).tocsr()
    W.sum_duplicates()
    m = float(np.abs(W.data).mean()) if W.nnz else 1.0
    W.data = np.maximum(W.data, floor * m)
    return W


def disk_map(v: np.ndarray, f: np.ndarray, loop: np.ndarray, s_loop: np.ndarray) -> np.ndarray:
    """(n, 2) harmonic map of a triangle mesh to the unit disk; vertex ``loop[i]`` goes to the
    angle 2 pi ``s_loop[i]``.  Vertices not connected to the loop stay at the origin."""
    from scipy.sparse.linalg import spsolve
    n = len(v)
    W = cotan_laplacian(v, f)
    uv = np.zeros((n, 2))
    uv[loop] = np.column_stack([np.cos(2 * np.pi * s_loop), np.sin(2 * np.pi * s_loop)])
    fixed = np.zeros(n, bool); fixed[loop] = True
    used = np.zeros(n, bool); used[f.ravel()] = True
    free = np.flatnonzero(~fixed & used)
    if len(free):
        L = (sp.diags(np.asarray(W.sum(1)).ravel()) - W).tocsr()
        Lff = L[free][:, free].tocsc()
        rhs = -(L[free][:, loop] @ uv[loop])
        uv[free] = np.column_stack([spsolve(Lff, rhs[:, 0]), spsolve(Lff, rhs[:, 1])])
    return uv


def _cum_length(pts: np.ndarray) -> np.ndarray:
    """Arc-length parameter in [0, 1) of the points of a closed polyline."""
    seg = np.linalg.norm(np.roll(pts, -1, axis=0) - pts, axis=1)
    s = np.r_[0.0, np.cumsum(seg)[:-1]]
    return s / seg.sum()


def _lis(seq: np.ndarray) -> np.ndarray:
    """Indices of a longest strictly increasing subsequence of ``seq``."""
    import bisect
    tails, tails_i, prev = [], [], -np.ones(len(seq), np.int64)
    for i, x in enumerate(seq):
        j = bisect.bisect_left(tails, x)
        if j == len(tails):
            tails.append(x); tails_i.append(i)
        else:
            tails[j] = x; tails_i[j] = i
        prev[i] = tails_i[j - 1] if j > 0 else -1
    out = []
    i = tails_i[-1] if tails_i else -1
    while i >= 0:
        out.append(i); i = prev[i]
    return np.array(out[::-1], np.int64)


def smooth_density(s: np.ndarray, t: np.ndarray, sigma: float) -> np.ndarray:
    """Re-spaced cyclic correspondence: ``s`` (k,) loop parameters in [0, 1) of the points of a
    closed polyline whose own arc-length parameters are ``t`` (k,) (both increasing cyclically
    in the same sense, s lifted by the caller's orientation).  The spacing ratio ds / dt of each
    segment is smoothed by a circular Gaussian of ``sigma`` segments (weighted by dt), the new
    increments are ratio x dt scaled to sum 1, and the result is offset to keep the mean of
    s - t; the cyclic order is kept (all increments stay positive).  sigma <= 0: s unchanged."""
    if sigma <= 0:
        return s
    k = len(s)
    ds = np.diff(np.r_[s, s[0] + 1.0]) % 1.0
    dt = np.diff(np.r_[t, t[0] + 1.0]) % 1.0
    dt = np.maximum(dt, 1e-12)
    off = np.arange(-int(np.ceil(4 * sigma)), int(np.ceil(4 * sigma)) + 1)
    g = np.exp(-0.5 * (off / sigma) ** 2)
    num = np.zeros(k); den = np.zeros(k)
    for o, w in zip(off, g):
        num += w * np.roll(ds, -o); den += w * np.roll(dt, -o)
    inc = (num / den) * dt
    inc /= inc.sum()
    out = np.r_[0.0, np.cumsum(inc)[:-1]]
    lift = np.unwrap(2 * np.pi * s) / (2 * np.pi)
    out += np.mean(lift - out)
    return out % 1.0


def cap_gaps(s: np.ndarray, cap: float, n_iter: int = 50) -> np.ndarray:
    """Re-spaced cyclic correspondence: ``s`` (k,) loop parameters (increasing cyclically,
    lifted or not) of k points on a closed loop of parameter length 1; every gap between
    consecutive points (the last one wraps to the first) is limited to ``cap`` x the mean gap
    1 / k, the excess of the capped gaps given to the others in proportion to their own
    length (repeated until no gap exceeds the cap), and the result offset to keep the mean of
    the lifted parameters.  The cyclic order is kept (all gaps stay positive).  ``cap`` <= 0:
    s unchanged; ``cap`` must be > 1 otherwise (a cap of 1 would force even gaps, < 1 is
    impossible).  Returns (k,) parameters in [0, 1)."""
    if cap <= 0:
        return s
    if cap <= 1.0:
        raise ValueError(f"cap_gaps: cap={cap}, expected > 1 (or <= 0 = off)")
    k = len(s)
    lift = np.unwrap(2 * np.pi * np.asarray(s, float)) / (2 * np.pi)
    g = np.diff(np.r_[lift, lift[0] + 1.0])
    if (g <= 0).any():
        raise ValueError("cap_gaps: parameters are not in cyclic order")
    lim = cap / k
    for _ in range(n_iter):
        over = g > lim * (1 + 1e-12)
        if not over.any():
            break
        excess = (g[over] - lim).sum()
        g[over] = lim
        free = ~over & (g < lim)
        g[free] += excess * g[free] / g[free].sum()
    out = lift[0] + np.r_[0.0, np.cumsum(g)[:-1]]
    out += np.mean(lift - out)
    return out % 1.0


def smooth_correspondence(tr: np.ndarray, out: np.ndarray, sigma: float,
                          n_grid: int = 4096) -> np.ndarray:
    """The lifted cyclic correspondence ``out`` (k,) (increasing in ``tr`` (k,), the rim points'
    own parameters in [0, 1) increasing from 0; out(tr + 1) = out(tr) + 1) convolved with a
    circular Gaussian of ``sigma`` (in tr units) on a uniform grid of ``n_grid`` points and read
    back at tr.  The convolution of an increasing function with a positive kernel is
    increasing, so the cyclic order is kept; a linear ``out`` (constant spacing) is returned
    unchanged (the kernel is symmetric).  How far one point's value moves the result is
    spread over about +-2 sigma and scaled down by the kernel's width.  sigma <= 0: out."""
    if sigma <= 0:
        return out
    tr = np.asarray(tr, float); out = np.asarray(out, float)
    u = np.arange(n_grid) / n_grid
    xp = np.r_[tr[-1] - 1.0, tr, tr[0] + 1.0]
    fp = np.r_[out[-1] - 1.0, out, out[0] + 1.0]
    r = np.interp(u, xp, fp) - u                       # periodic residual
    k = np.fft.rfftfreq(n_grid, d=1.0 / n_grid)
    g = np.exp(-0.5 * (2 * np.pi * k * sigma) ** 2)   # Fourier transform of the Gaussian
    rs = np.fft.irfft(np.fft.rfft(r) * g, n_grid)
    rs = np.r_[rs, rs[0]]
    return tr + np.interp(tr, np.r_[u, 1.0], rs)


def smooth_loop(pts: np.ndarray, sigma: float) -> np.ndarray:
    """The closed polyline ``pts`` (l, 3) with every vertex replaced by the mean of the loop's
    vertices weighted by a Gaussian of ``sigma`` [mm] in arc length (cyclic; each vertex also
    weighted by the arc length it stands for, half its two edges), so vertex i of the result
    is the smoothed position of vertex i (a stair-stepped label-map outline becomes a smooth
    curve with the same vertex parameters).  sigma <= 0: pts."""
    if sigma <= 0:
        return pts
    pts = np.asarray(pts, float)
    seg = np.linalg.norm(np.roll(pts, -1, axis=0) - pts, axis=1)
    L = seg.sum()
    s = np.r_[0.0, np.cumsum(seg)[:-1]]
    w_v = 0.5 * (seg + np.roll(seg, 1))
    out = np.empty_like(pts)
    h = 4.0 * sigma
    for i in range(len(pts)):
        d = (s - s[i] + 0.5 * L) % L - 0.5 * L
        m = np.abs(d) <= h
        w = w_v[m] * np.exp(-0.5 * (d[m] / sigma) ** 2)
        out[i] = (w[:, None] * pts[m]).sum(0) / w.sum()
    return out


def rim_correspondence(rim_pts: np.ndarray, loop_pts: np.ndarray, blend: float = 0.0,
                       allowed: np.ndarray | None = None, density_sigma: float = 0.0,
                       rim_ref: np.ndarray | None = None,
                       gap_cap: float = 0.0,
                       anchor_sigma: float = 0.0,
                       loop_sigma: float = 0.0) -> tuple[np.ndarray, dict]:
    """Loop parameter (k,) in [0, 1) of each template rim point (ordered loop (k, 3)) on the
    target boundary loop (ordered (l, 3)): anchors = rim points whose closest loop points keep
    the cyclic order (longest increasing run, either orientation), the rest by template arc
    length between anchors.  ``blend`` in [0, 1] mixes that with the rim's plain arc length
    (the template's rim spacing carried over whole, with the offset that matches the anchored
    map on average): 0 = anchored, 1 = arc length; any mix keeps the cyclic order.
    ``allowed`` (k,) bool: only these rim points may be anchors (e.g. the template's corners;
    all when fewer than three of them are in the increasing run).  ``density_sigma`` > 0: the
    rim spacing ratio is smoothed over that many rim segments (:func:`smooth_density`).
    ``rim_ref`` (k, 3): the rim points' positions whose arc length is "the rim's arc length"
    above (e.g. the undeformed template's; default ``rim_pts``: the registration's squeezes and
    stretches of the rim are then carried over).  ``gap_cap`` > 0: then every gap between
    consecutive rim points on the loop is limited to that many mean gaps (:func:`cap_gaps`;
    0 = off)."""
    if not 0.0 <= blend <= 1.0:
        raise ValueError(f"rim_correspondence: blend={blend}, expected 0..1")
    s_loop = _cum_length(loop_pts)
    tree = cKDTree(smooth_loop(loop_pts, loop_sigma) if loop_sigma > 0 else loop_pts)
    # closest loop vertex parameter (a dense loop: vertex spacing << rim spacing)
    _, j = tree.query(rim_pts)
    s = s_loop[j]
    best = None
    n = len(rim_pts)
    for sign in (1.0, -1.0):
        sq = (sign * (s - s[0])) % 1.0
        for start in range(0, n, max(1, n // 16)):
            # re-base the cycle at ``start`` so a wrong first anchor does not spoil the run
            order = np.roll(np.arange(n), -start)
            q = (sq[order] - sq[start]) % 1.0
            keep = _lis(q)
            if best is None or len(keep) > len(best[3]):
                best = (sign, start, order, keep, q, sq)
    sign, start, order, keep, q, sq = best
    if allowed is not None:
        k2 = keep[np.asarray(allowed, bool)[order[keep]]]
        if len(k2) >= 3:
            keep = k2
    t_rim = _cum_length(rim_pts if rim_ref is None else np.asarray(rim_ref, float))
    ta = (t_rim[order[keep]] - t_rim[start]) % 1.0
    qa = q[keep]
    xp = np.r_[ta[-1] - 1.0, ta, ta[0] + 1.0]
    fp = np.r_[qa[-1] - 1.0, qa, qa[0] + 1.0]
    tr = (t_rim - t_rim[start]) % 1.0
    out = np.interp(tr, xp, fp)
    if anchor_sigma > 0:  # the anchored map low-passed over anchor_sigma mean rim segments
        out = smooth_correspondence(tr, out, anchor_sigma / n)
    if blend > 0:  # both increasing in tr (lifted), so is their mix
        out = (1.0 - blend) * out + blend * (tr + np.mean(out - tr))
    if density_sigma > 0:  # out is increasing in tr from the start point (lifted)
        out = smooth_density(out % 1.0, tr, density_sigma)
        out = np.unwrap(2 * np.pi * out) / (2 * np.pi)
    if gap_cap > 0:  # out is increasing from the start point (lifted); the loop's sense is
        # sign (s_final below), the same gaps either way
        out = cap_gaps(out % 1.0, gap_cap)
        out = np.unwrap(2 * np.pi * out) / (2 * np.pi)
    s_final = (s[0] + sign * (out + sq[start])) % 1.0
    return s_final, dict(n_anchors=int(len(keep)), n_rim=int(n), reversed=bool(sign < 0))


def locate(uv: np.ndarray, f: np.ndarray, q: np.ndarray, k: int = 24):
    """Triangle and barycentric coordinates of 2D points q (p, 2) in the 2D triangulation
    (uv (n, 2), f (m, 3)); a point outside every candidate triangle gets the candidate with the
    least-negative barycentric coordinate, clamped."""
    tri = uv[f]
    cen = tri.mean(1)
    tree = cKDTree(cen)
    k = min(k, len(f))
    _, idx = tree.query(q, k=k)
    idx = idx.reshape(len(q), -1)
    a = tri[idx, 0]; b = tri[idx, 1]; c = tri[idx, 2]
    v0 = b - a; v1 = c - a; v2 = q[:, None, :] - a
    den = v0[..., 0] * v1[..., 1] - v1[..., 0] * v0[..., 1]
    den = np.where(np.abs(den) > 1e-300, den, 1e-300)
    l1 = (v2[..., 0] * v1[..., 1] - v1[..., 0] * v2[..., 1]) / den
    l2 = (v0[..., 0] * v2[..., 1] - v2[..., 0] * v0[..., 1]) / den
    l0 = 1 - l1 - l2
    lam = np.stack([l0, l1, l2], -1)
    score = lam.min(-1)
    j = score.argmax(1)
    r = np.arange(len(q))
    bary = np.clip(lam[r, j], 0, None)
    bary /= bary.sum(1, keepdims=True)
    return idx[r, j], bary, score[r, j]


def metric_relax(uv_t: np.ndarray, sheet_v: np.ndarray, sheet_f: np.ndarray, uv_q: np.ndarray,
                 edges: np.ndarray, fixed: np.ndarray, n_iter: int,
                 edge_w: np.ndarray | None = None) -> np.ndarray:
    """Re-solve the free points of a graph embedded in the sheet's disk map so that their 3D
    edge lengths on the sheet become even: ``n_iter`` times, each edge (e (k, 2) into uv_q
    (n, 2)) gets the weight of the sheet map's scale factor at its midpoint (3D length per
    disk length: sqrt(3D area / disk area) of the sheet triangle there; a heavier edge is
    pulled shorter in the disk, so edges where the map shrinks the sheet get short in the disk
    and about as long as the rest on the sheet), and the free points (not ``fixed`` (n,) bool)
    are the weighted harmonic solution with the fixed ones held.  The map stays one-to-one on a
    disk with a convex fixed boundary (positive weights, Tutte/Floater).  ``edge_w`` (k,) > 0: a
    further factor on each edge's weight (e.g. > 1 on the rim band: those edges pulled
    shorter; None = 1).  Returns uv (n, 2)."""
    from scipy.sparse.linalg import spsolve
    tri2 = uv_t[sheet_f]
    a2 = 0.5 * np.abs((tri2[:, 1, 0] - tri2[:, 0, 0]) * (tri2[:, 2, 1] - tri2[:, 0, 1])
                      - (tri2[:, 2, 0] - tri2[:, 0, 0]) * (tri2[:, 1, 1] - tri2[:, 0, 1]))
    t3 = sheet_v[sheet_f]
    a3 = 0.5 * np.linalg.norm(np.cross(t3[:, 1] - t3[:, 0], t3[:, 2] - t3[:, 0]), axis=1)
    lam_f = np.sqrt(a3 / np.maximum(a2, 1e-300 + 1e-12 * a2.max()))
    if edge_w is not None:
        edge_w = np.asarray(edge_w, float)
        if edge_w.shape != (len(edges),) or not (edge_w > 0).all():
            raise ValueError(f"metric_relax: edge_w must be ({len(edges)},) and > 0")
    n = len(uv_q)
    uv = uv_q.copy()
    free = np.flatnonzero(~fixed)
    fx = np.flatnonzero(fixed)
    for _ in range(int(n_iter)):
        mid = 0.5 * (uv[edges[:, 0]] + uv[edges[:, 1]])
        fi, _, _ = locate(uv_t, sheet_f, mid)
        w = lam_f[fi] if edge_w is None else lam_f[fi] * edge_w
        W = sp.coo_matrix((np.r_[w, w], (np.r_[edges[:, 0], edges[:, 1]],
                                         np.r_[edges[:, 1], edges[:, 0]])), shape=(n, n)).tocsr()
        L = (sp.diags(np.asarray(W.sum(1)).ravel()) - W).tocsr()
        Lff = L[free][:, free].tocsc()
        rhs = -(L[free][:, fx] @ uv[fx])
        uv[free] = np.column_stack([spsolve(Lff, rhs[:, 0]), spsolve(Lff, rhs[:, 1])])
    return uv


def graph_depth(edges: np.ndarray, n: int, sources: np.ndarray) -> np.ndarray:
    """(n,) number of edges (``edges`` (k, 2)) from each node to the nearest of ``sources``
    (breadth first; nodes not connected to a source get a large value)."""
    A = sp.coo_matrix((np.ones(2 * len(edges)), (np.r_[edges[:, 0], edges[:, 1]],
                                                 np.r_[edges[:, 1], edges[:, 0]])),
                      shape=(n, n)).tocsr()
    d = np.full(n, 1e9)
    front = np.zeros(n, bool); front[np.asarray(sources)] = True
    k = 0
    while front.any():
        d[front] = k
        nxt = (A @ front.astype(float)) > 0
        front = nxt & (d > k)
        k += 1
    return d


def map_face_onto_sheet(sheet_v: np.ndarray, sheet_f: np.ndarray, X: np.ndarray,
                        quads: np.ndarray, rim_blend: float = 0.0,
                        corner_anchors: bool = False, density_sigma: float = 0.0,
                        metric_iterations: int = 0, X_ref: np.ndarray | None = None,
                        gap_cap: float = 0.0,
                        rim_band: tuple[int, float] | None = None,
                        return_layout: bool = False, anchor_sigma: float = 0.0,
                        loop_sigma: float = 0.0):
    """New positions (n, 3) of the nodes of a quad face (``quads`` (q, 4) into X (n, 3), a disk)
    on the open sheet (``sheet_v`` (nv, 3) mm, ``sheet_f`` (m, 3)); rows of nodes not in
    ``quads`` are returned unchanged; ``rim_blend``: see :func:`rim_correspondence`;
    ``corner_anchors``: only the face's corner nodes (rim nodes in one or three quads) anchor
    the rim correspondence; ``density_sigma``: see :func:`rim_correspondence`;
    ``metric_iterations`` > 0: the face's disk positions are re-solved that many times with
    the sheet's metric (:func:`metric_relax`), rim held; ``X_ref`` (n, 3): reference positions
    of the face's nodes (e.g. the undeformed template) whose rim arc length the correspondence
    uses (``rim_ref`` of :func:`rim_correspondence`); ``gap_cap``: see
    :func:`rim_correspondence`; ``rim_band`` = (rows, weight): in the metric re-solve the edges with a node less than
    ``rows`` edges from the rim get ``weight`` x their weight (``edge_w`` of
    :func:`metric_relax`; the band of cells along the rim is kept narrow where the sheet map
    would stretch it across; None = off).  Returns (positions, info); with ``return_layout``
    (positions, info, layout), layout = dict(v, f: the sheet with its holes closed by fans;
    uv_t (nv, 2): its disk map; uv_q (n, 2): the face nodes' disk positions, rows of nodes
    not in ``quads`` unused); ``anchor_sigma``, ``loop_sigma``: see :func:`rim_correspondence`."""
    sheet_v, sheet_f, n_holes = fill_holes_fan(sheet_v, sheet_f)
    loop_t = boundary_loop(sheet_f, sheet_v)
    rim = boundary_loop(quads, X)
    allowed = None
    if corner_anchors:
        cnt = np.bincount(quads.ravel(), minlength=len(X))
        allowed = cnt[rim] != 2
    s_rim, info = rim_correspondence(X[rim], sheet_v[loop_t], blend=rim_blend, allowed=allowed,
                                     density_sigma=density_sigma,
                                     rim_ref=None if X_ref is None else X_ref[rim],
                                     gap_cap=gap_cap, anchor_sigma=anchor_sigma,
                                     loop_sigma=loop_sigma)
    uv_t = disk_map(sheet_v, sheet_f, loop_t, _cum_length(sheet_v[loop_t]))
    tri = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    uv_q = disk_map(X, tri, rim, s_rim)
    nodes = np.unique(quads)
    if metric_iterations > 0:
        e = np.concatenate([quads[:, [k, (k + 1) % 4]] for k in range(4)])
        e = np.unique(np.sort(e, axis=1), axis=0)
        fixed = np.ones(len(X), bool); fixed[nodes] = False; fixed[rim] = True
        edge_w = None
        if rim_band is not None and rim_band[0] > 0 and rim_band[1] != 1.0:
            depth = graph_depth(e, len(X), rim)
            near = np.minimum(depth[e[:, 0]], depth[e[:, 1]]) < int(rim_band[0])
            edge_w = np.where(near, float(rim_band[1]), 1.0)
        uv_q = metric_relax(uv_t, sheet_v, sheet_f, uv_q, e, fixed, metric_iterations,
                            edge_w=edge_w)
    fi, bary, score = locate(uv_t, sheet_f, uv_q[nodes])
    out = X.copy()
    out[nodes] = np.einsum("pk,pkd->pd", bary, sheet_v[sheet_f[fi]])
    info.update(n_outside=int((score < -1e-9).sum()), n_holes_filled=n_holes)
    if return_layout:
        return out, info, dict(v=sheet_v, f=sheet_f, uv_t=uv_t, uv_q=uv_q)
    return out, info

"""Cross-section-aware placement of a structured meniscus template on its target.

The meniscus template (:func:`kneeprep.geometry.templates.meniscus_template`) is a structured
(n_circ x n_radial x n_height) block: node (i, j, k) = i circumferential (anterior -> posterior
horn), j radial (inner rim -> periphery), k height (inferior -> superior) has index
``i + (n_circ + 1) * (j + (n_radial + 1) * k)``.  Each circumferential *station* i is a
(n_radial + 1) x (n_height + 1) quad grid whose border runs over the inferior face, the
periphery, the superior face and the inner rim.

After the boundary nodes have been projected onto their target parts
(:func:`kneeprep.geometry.morph.project_guarded`), a 3-D harmonic interior lets neighbouring
stations shear into each other, and the registration leaves the boundary nodes unevenly spread
along the cross-section contours.  :func:`place_stations` rebuilds the placement station by
station:

1. a centreline through the station centroids (smoothed, stations re-spaced evenly by arc
   length); station i's plane passes through its centreline point, normal to the centreline;
2. every border node of an inner station slides on its target part (part-boundary polyline
   for the edge nodes) into its station plane (alternating plane projection and target
   projection);
3. the nodes of each of the station's four sides are spread evenly by arc length between the
   side's corner nodes (and slid back onto the target and the plane);
4. interior nodes of every station by transfinite (Coons) interpolation of its four sides;
   the end stations (horn end caps) are re-projected onto their end-cap parts.

The result is a starting point for the untangling / smoothing / optimisation steps of the
morph (they run unchanged afterwards).
"""
from __future__ import annotations

import numpy as np

from kneeprep.errors import MeshError


_DEBUG: dict = {}


def meniscus_grid(template) -> np.ndarray:
    """Node index grid of a meniscus template.

    Parameters
    ----------
    template : HexTemplate
        A template of kind "meniscus" with params n_circ, n_radial, n_height.

    Returns
    -------
    ndarray, int, shape (n_height + 1, n_radial + 1, n_circ + 1)
        G[k, j, i] = node index of (circumferential i, radial j, height k).
    """
    p = template.params
    try:
        nc, nr, nh = int(p["n_circ"]), int(p["n_radial"]), int(p["n_height"])
    except KeyError as e:
        raise MeshError(f"template {template.name}: meniscus params lack {e}") from None
    n = (nc + 1) * (nr + 1) * (nh + 1)
    if len(template.nodes) != n:
        raise MeshError(f"template {template.name}: {len(template.nodes)} nodes, expected "
                        f"{n} for a {nc} x {nr} x {nh} structured meniscus block")
    G = np.arange(n).reshape(nh + 1, nr + 1, nc + 1)
    # the first element must be the cell (0, 0, 0) of the grid
    if set(template.elements[0].tolist()) != {G[0, 0, 0], G[0, 0, 1], G[0, 1, 1], G[0, 1, 0],
                                               G[1, 0, 0], G[1, 0, 1], G[1, 1, 1], G[1, 1, 0]}:
        raise MeshError(f"template {template.name}: element 0 is not the first cell of the "
                        f"structured grid (node numbering differs)")
    return G


def coons_patch(bottom: np.ndarray, top: np.ndarray, inner: np.ndarray,
                outer: np.ndarray) -> np.ndarray:
    """Transfinite (Coons) interpolation of a quad grid from its four sides.

    Parameters
    ----------
    bottom, top : ndarray, shape (nr + 1, 3)
        Sides k = 0 and k = nh, ordered j = 0..nr (mm).
    inner, outer : ndarray, shape (nh + 1, 3)
        Sides j = 0 and j = nr, ordered k = 0..nh; their ends must be the corners of
        ``bottom`` / ``top``.

    Returns
    -------
    ndarray, shape (nh + 1, nr + 1, 3)
        P[k, j]; equal to the sides on the border.  The parameters of the interior nodes are
        the normalised arc lengths of the nodes along the sides (blended linearly between
        opposite sides), so an evenly spaced border gives u = j / nr, v = k / nh.
    """
    B, T, I, O = (np.asarray(a, float) for a in (bottom, top, inner, outer))
    nr = len(B) - 1; nh = len(I) - 1

    def s(P):
        d = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(P, axis=0), axis=1))]
        return d / d[-1] if d[-1] > 0 else np.linspace(0, 1, len(P))

    uB, uT, vI, vO = s(B), s(T), s(I), s(O)
    # parameters of node (k, j): u blended between bottom and top, v between inner and outer
    vk = np.linspace(0, 1, nh + 1)[:, None]; uj = np.linspace(0, 1, nr + 1)[None, :]
    u = (1 - vk) * uB[None, :] + vk * uT[None, :]
    v = (1 - uj) * vI[:, None] + uj * vO[:, None]
    u = u[..., None]; v = v[..., None]
    P = ((1 - v) * B[None, :, :] + v * T[None, :, :]
         + (1 - u) * I[:, None, :] + u * O[:, None, :]
         - ((1 - u) * (1 - v) * B[0] + u * (1 - v) * B[-1]
            + (1 - u) * v * T[0] + u * v * T[-1]))
    P[0] = B; P[-1] = T; P[:, 0] = I; P[:, -1] = O
    return P


def even_polyline(P: np.ndarray) -> np.ndarray:
    """Nodes of a polyline moved along it to even arc-length spacing (ends fixed).

    Parameters
    ----------
    P : ndarray, shape (m, 3)

    Returns
    -------
    ndarray, shape (m, 3)
        Points at arc length k / (m - 1) of the polyline's length, k = 0..m-1.
    """
    P = np.asarray(P, float)
    d = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(P, axis=0), axis=1))]
    if d[-1] <= 0:
        return P.copy()
    s = np.linspace(0, d[-1], len(P))
    out = np.column_stack([np.interp(s, d, P[:, c]) for c in range(P.shape[1])])
    out[0] = P[0]; out[-1] = P[-1]
    return out


def _smooth_centreline(C: np.ndarray, n_iter: int = 4) -> np.ndarray:
    """Centreline points (m, 3): a few Laplacian sweeps (ends fixed), then even spacing."""
    C = C.copy()
    for _ in range(n_iter):
        C[1:-1] = 0.5 * C[1:-1] + 0.25 * (C[:-2] + C[2:])
    return even_polyline(C)


class _GroupProjector:
    """Projects any subset of boundary nodes onto their own target parts (the morph's
    projector groups)."""

    def __init__(self, proj, n: int):
        self.fns = []
        self.group = -np.ones(n, int)
        for g, (idx, fn) in enumerate(proj.groups.values()):
            self.group[idx] = g
            self.fns.append(fn)

    def __call__(self, ids: np.ndarray, P: np.ndarray) -> np.ndarray:
        P = P.copy()
        g = self.group[ids]
        for gi in np.unique(g):
            if gi < 0:
                continue
            m = g == gi
            P[m] = self.fns[gi](P[m])[0]
        return P


def _station_sides(G: np.ndarray, i: int):
    """Index arrays of the four sides of station i: bottom (j), top (j), inner (k), outer (k)."""
    return G[0, :, i], G[-1, :, i], G[:, 0, i], G[:, -1, i]


def _contour_2d(tgt, c, n, e_a, e_b, radius):
    """Segments (m, 2, 2) of the plane (point c, normal n) through the target surface, in the
    plane coordinates (along e_a, e_b), within ``radius`` of c."""
    v = tgt.v; f = tgt.f
    d = (v - c) @ n
    df = d[f]
    m = (df.min(1) < 0) & (df.max(1) >= 0)
    f = f[m]; df = df[m]
    pts = []
    for a, b in ((0, 1), (1, 2), (2, 0)):
        x = (df[:, a] < 0) != (df[:, b] < 0)
        w = np.where(x, df[:, a] / np.where(x, df[:, a] - df[:, b], 1.0), np.nan)
        pts.append(v[f[:, a]] + w[:, None] * (v[f[:, b]] - v[f[:, a]]))
    P = np.stack(pts, 1)  # (m, 3 edges, 3); two edges of each triangle are crossed
    ok = ~np.isnan(P[..., 0])
    keep = ok.sum(1) == 2
    P = P[keep]; ok = ok[keep]
    order = np.argsort(~ok, axis=1, kind="stable")[:, :2]
    S = np.take_along_axis(P, order[..., None], axis=1)
    S = S[np.linalg.norm(S.mean(1) - c, axis=1) < radius]
    return np.stack([(S - c) @ e_a, (S - c) @ e_b], axis=-1)


def _span_at(S: np.ndarray, a: float):
    """(b_min, b_max) of the contour segments S (m, 2, 2) crossing the line a = const."""
    a0 = S[:, 0, 0]; a1 = S[:, 1, 0]
    m = (np.minimum(a0, a1) <= a) & (np.maximum(a0, a1) >= a) & (a0 != a1)
    if m.sum() < 2:
        return None
    w = (a - a0[m]) / (a1[m] - a0[m])
    b = S[m, 0, 1] + w * (S[m, 1, 1] - S[m, 0, 1])
    return float(b.min()), float(b.max())


def _truncate_inner(X, G, i, tgt, c, n, h_min, cut_always=False):
    """Inner rim of station i cut where the target is ``h_min`` thick (if its labelled inner
    side is shorter; with ``cut_always`` in every station):
    returns the new (bottom-inner, top-inner) corners or None."""
    bi, ti = X[G[0, 0, i]], X[G[-1, 0, i]]
    h_lab = float(np.linalg.norm(ti - bi))
    if h_lab >= h_min and not cut_always:
        return None
    outer_mid = 0.5 * (X[G[0, -1, i]] + X[G[-1, -1, i]])
    inner_mid = 0.5 * (bi + ti)
    e_a = inner_mid - outer_mid; e_a = e_a - (e_a @ n) * n
    width = float(np.linalg.norm(e_a))
    if width <= 0:
        return None
    e_a = e_a / width
    e_b = np.cross(n, e_a)
    S = _contour_2d(tgt, c, n, e_a, e_b, radius=2.0 * width)
    if len(S) < 3:
        return None
    a_in = float((inner_mid - c) @ e_a); a_out = float((outer_mid - c) @ e_a)
    # walk outward from the labelled inner rim until the section is h_min thick
    lo, hi = 0.5 * (a_in + a_out), a_in  # lo: thick enough (checked), hi: too thin
    sp = _span_at(S, lo)
    if sp is None or sp[1] - sp[0] < h_min:
        return None
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        sp = _span_at(S, mid)
        if sp is not None and sp[1] - sp[0] >= h_min:
            lo = mid
        else:
            hi = mid
    b0, b1 = _span_at(S, lo)
    return c + lo * e_a + b0 * e_b, c + lo * e_a + b1 * e_b


def place_stations(X: np.ndarray, G: np.ndarray, proj, tgt=None, n_outer: int = 3,
                   n_plane: int = 4, spacing: bool = True, inner_height_min: float = 0.0,
                   n_end: int = 1, move_inner: bool = True, cut_always: bool = False,
                   axis=None):
    """Station-by-station placement of a meniscus block on its target (module docstring).

    Parameters
    ----------
    X : ndarray, shape (n, 3)
        Node positions (mm) with the boundary nodes on (or near) their target parts.
    G : ndarray, int, shape (nh + 1, nr + 1, nc + 1)
        :func:`meniscus_grid` of the template.
    proj : kneeprep.geometry.morph._Projector
        The morph's projector (``groups``: name -> (node indices, closest-point function)).
    tgt : kneeprep.geometry.morph.Surface
        The whole target surface (needed when ``inner_height_min`` > 0).
    n_outer : int
        Rounds of (even side spacing, plane + target projection).
    n_plane : int
        Alternating plane / target projections per round.
    spacing : bool
        Spread each side's nodes evenly by arc length.
    inner_height_min : float
        Stations whose labelled inner rim is shorter than this (mm) have their inner rim cut
        where the target section is this thick (the wedge tip is left out); their inner-rim
        nodes then slide on the cut face instead of the target.
    n_end : int
        Stations this close to either end (the end caps: 1) are only projected onto the
        target, not into a plane.
    move_inner : bool
        Move the inner-rim side (and its corners) too; False keeps them where the projection
        put them.
    cut_always : bool
        Cut every inner station's rim where the section is inner_height_min thick (a blunt
        inner wall taller than that is kept: the cut is at the wall).
    axis : (point (3,), direction (3,)) or None
        If given, station i's plane contains this axis and its centreline point (the
        template's stations are half-planes around its superior axis; the morph passes that
        axis mapped by the alignment), so no two station planes cross inside the meniscus;
        else the plane is normal to the centreline.

    Returns
    -------
    X : ndarray, shape (n, 3)
        New positions: border nodes on their target parts, interior nodes by Coons patches.
    proj : projector
        ``proj`` itself, or a copy whose groups put the cut inner-rim nodes on the cut face.
    """
    X = np.array(X, float)
    nh1, nr1, nc1 = G.shape
    pg = _GroupProjector(proj, len(X))
    loops = [np.concatenate([G[0, :, i], G[1:, -1, i], G[-1, -2::-1, i], G[-2:0:-1, 0, i]])
             for i in range(nc1)]
    if (pg.group[np.concatenate(loops)] < 0).any():
        raise MeshError("meniscus station border node without a target part (template sets "
                        "and the structured grid disagree)")
    C = np.array([X[lp].mean(0) for lp in loops])
    # stations near the ends keep their place (no plane there); the rest is evened out
    a, b = max(n_end - 1, 0), nc1 - max(n_end, 1)
    C[a:b + 1] = _smooth_centreline(C[a:b + 1])
    tan = np.zeros_like(C)
    tan[1:-1] = C[2:] - C[:-2]
    if axis is not None:  # planes through a common axis (never cross inside the meniscus)
        p0, d = (np.asarray(a, float) for a in axis)
        d = d / np.linalg.norm(d)
        ta = np.cross(d[None, :], C - p0)
        ta *= np.sign((ta * tan).sum(1))[:, None]
        tan[1:-1] = ta[1:-1]
    tan /= np.maximum(np.linalg.norm(tan, axis=1, keepdims=True), 1e-12)

    def to_plane(i, ids, P):
        if i < n_end or i > nc1 - 1 - n_end:  # end caps (and next stations): target only
            return pg(ids, P)
        for _ in range(n_plane):
            P = P - ((P - C[i]) @ tan[i])[:, None] * tan[i]
            P = pg(ids, P)
        return P

    cut = np.zeros(nc1, bool)
    _DEBUG.update(C=C, tan=tan)
    for _ in range(n_outer):
        for i in range(nc1):
            ids = loops[i]
            if not move_inner:
                ids = ids[~np.isin(ids, G[:, 0, i])]
            X[ids] = to_plane(i, ids, X[ids])
            inner = G[:, 0, i]
            cut[i] = False
            if inner_height_min > 0 and n_end <= i <= nc1 - 1 - n_end:
                tc = _truncate_inner(X, G, i, tgt, C[i], tan[i], inner_height_min,
                                     cut_always)
                if tc is not None:
                    cut[i] = True
                    w = np.linspace(0, 1, nh1)[:, None]
                    X[inner] = (1 - w) * tc[0] + w * tc[1]
            for si, side in enumerate(_station_sides(G, i) if spacing else ()):
                if (cut[i] or not move_inner) and si == 2:
                    continue
                mid = side[1:-1]
                if len(mid):
                    X[mid] = even_polyline(X[side])[1:-1]
            keep = ids if not cut[i] else ids[~np.isin(ids, inner)]
            X[keep] = to_plane(i, keep, X[keep])
    for i in range(nc1):
        b, t, a, o = _station_sides(G, i)
        P = coons_patch(X[b], X[t], X[a], X[o])
        sub = G[1:-1, 1:-1, i].ravel()
        X[sub] = P[1:-1, 1:-1].reshape(-1, 3)
        if i == 0 or i == nc1 - 1:  # end-cap face nodes back onto the end-cap part
            X[sub] = pg(sub, X[sub])
    if not cut.any():
        return X, proj
    return X, _cut_projector(proj, X, G, cut)


def _cut_projector(proj, X, G, cut):
    """Copy of ``proj`` in which the inner-rim nodes of the cut stations slide on the cut inner
    face (its quads as placed), their corner nodes on the cut face's bottom / top lines."""
    import copy
    from kneeprep.geometry.morph import Polyline, Surface
    nh1, nr1, nc1 = G.shape
    F = G[:, 0, :]  # inner face grid (k, i)
    q = np.stack([F[:-1, :-1], F[:-1, 1:], F[1:, 1:], F[1:, :-1]], -1).reshape(-1, 4)
    tri = np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]])
    face = Surface(X, tri)
    lines = {}
    for k, nm in ((0, "inferior"), (nh1 - 1, "superior")):
        line = G[k, 0, :]
        lines[nm] = Polyline(X[line[:-1]], X[line[1:]])
    st = np.flatnonzero(cut)
    mid = G[1:-1, 0, :][:, st].ravel()
    bot = G[0, 0, st]; top = G[-1, 0, st]
    moved = np.concatenate([mid, bot, top])
    groups = {}
    for key, (idx, fn) in proj.groups.items():
        rest = idx[~np.isin(idx, moved)]
        if len(rest):
            groups[key] = (rest, fn)
    groups["inner_cut"] = (mid, face.closest)
    groups["inferior+inner_cut"] = (bot, lines["inferior"].closest)
    groups["inner_cut+superior"] = (top, lines["superior"].closest)
    p2 = copy.copy(proj)
    p2.groups = groups
    p2.fixed = proj.fixed.copy()
    return p2


# --------------------------------------------------------------------------- contour placement
def _chain_loops(S: np.ndarray, tol: float = 1e-6):
    """Closed (or open) polylines from unordered segments S (m, 2, d) whose end points match
    (within ``tol``).  Returns a list of (k, d) point arrays (a closed loop repeats no point)."""
    from scipy.spatial import cKDTree
    m = len(S)
    if m == 0:
        return []
    P = S.reshape(-1, S.shape[-1])
    tree = cKDTree(P)
    pairs = tree.query_pairs(tol, output_type="ndarray")
    # endpoint id: union of coincident end points
    parent = np.arange(len(P))
    for a, b in pairs:
        ra, rb = a, b
        while parent[ra] != ra:
            ra = parent[ra]
        while parent[rb] != rb:
            rb = parent[rb]
        if ra != rb:
            parent[max(ra, rb)] = min(ra, rb)
    for i in range(len(P)):
        r = i
        while parent[r] != r:
            r = parent[r]
        parent[i] = r
    ends = parent.reshape(m, 2)
    nbr: dict = {}
    for s, (u, v) in enumerate(ends):
        if u == v:
            continue
        nbr.setdefault(u, []).append((v, s))
        nbr.setdefault(v, []).append((u, s))
    used = np.zeros(m, bool)
    loops = []
    for s0 in range(m):
        if used[s0] or ends[s0, 0] == ends[s0, 1]:
            continue
        used[s0] = True
        chain = [ends[s0, 0], ends[s0, 1]]
        for direction in (1, -1):
            while True:
                cur = chain[-1] if direction == 1 else chain[0]
                nxt = [(v, s) for v, s in nbr.get(cur, []) if not used[s]]
                if not nxt:
                    break
                v, s = nxt[0]
                used[s] = True
                if direction == 1:
                    chain.append(v)
                else:
                    chain.insert(0, v)
        if len(chain) > 2 and chain[0] == chain[-1]:
            chain = chain[:-1]
        loops.append(P[np.array(chain)])
    return loops


def _arc(P: np.ndarray, closed: bool = True) -> np.ndarray:
    """Cumulative arc length at each vertex of a polyline (closed: with the closing edge, so
    the result has len(P) + 1 entries, the last = the perimeter)."""
    Q = np.vstack([P, P[:1]]) if closed else P
    return np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(Q, axis=0), axis=1))]


def _at_arc(P: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Points of the closed polyline P at arc lengths s (taken modulo the perimeter)."""
    d = _arc(P)
    Q = np.vstack([P, P[:1]])
    s = np.mod(s, d[-1])
    return np.column_stack([np.interp(s, d, Q[:, c]) for c in range(P.shape[1])])


def section_grid(loop: np.ndarray, nr: int, nh: int, h_cut: float):
    """Structured (nh + 1) x (nr + 1) grid on a meniscus cross-section.

    Parameters
    ----------
    loop : ndarray, shape (k, 2)
        Closed contour of the section in plane coordinates (a = inward radial, b = superior), mm.
    nr, nh : int
        Radial and height cells.
    h_cut : float
        The inner rim is cut where the section is this thick (mm): the inner side is the
        straight chord there (the wedge tip beyond is left out); > 0.

    Returns
    -------
    P : ndarray, shape (nh + 1, nr + 1, 2)
        Grid points (k height, j radial): the border on the contour (inner side: the chord),
        the interior by a Coons patch.
    Raises
    ------
    ValueError
        Section thinner than ``h_cut`` everywhere or no usable contour.
    """
    L = np.asarray(loop, float)
    if len(L) < 6 or h_cut <= 0:
        raise ValueError("section_grid: need a contour of >= 6 points and h_cut > 0")
    if _signed_area(L) < 0:
        L = L[::-1]  # counter-clockwise in (a, b): bottom runs toward +a
    a, b = L[:, 0], L[:, 1]
    segs = np.stack([L, np.roll(L, -1, axis=0)], 1)
    # inner cut: largest a at which the section is h_cut thick
    a_lo, a_hi = float(a.min()), float(a.max())
    grid_a = np.linspace(a_lo, a_hi, 200)
    th = np.array([np.diff(_span_at(segs, x) or (0.0, 0.0))[0] for x in grid_a])
    ok = np.flatnonzero(th >= h_cut)
    if len(ok) == 0:
        raise ValueError(f"section_grid: the section is nowhere {h_cut} mm thick")
    lo = grid_a[ok[-1]]; hi = grid_a[min(ok[-1] + 1, len(grid_a) - 1)]
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        sp = _span_at(segs, mid)
        if sp is not None and sp[1] - sp[0] >= h_cut:
            lo = mid
        else:
            hi = mid
    b0, b1 = _span_at(segs, lo)
    BI = np.array([lo, b0]); TI = np.array([lo, b1])
    # outer corners: support points of the section (scaled to a unit box) toward the lower /
    # upper outer diagonal
    W = max(a_hi - a_lo, 1e-9); H = max(float(b.max() - b.min()), 1e-9)
    u = (a - a_lo) / W; v = (b - b.min()) / H
    iBO = int(np.argmin(u + v)); iTO = int(np.argmin(u - v + 1))
    # the contour with the inner tip replaced by the chord: arc positions of the corners
    d = _arc(L); per = d[-1]

    def arc_of(p):
        # arc length of the contour point closest to p
        ab = segs[:, 1] - segs[:, 0]
        t = np.clip(((p - segs[:, 0]) * ab).sum(1) / np.maximum((ab * ab).sum(1), 1e-300), 0, 1)
        q = segs[:, 0] + t[:, None] * ab
        k = int(np.argmin(np.linalg.norm(q - p, axis=1)))
        return d[k] + t[k] * (d[k + 1] - d[k])

    sBO, sTO, sBI, sTI = d[iBO], d[iTO], arc_of(BI), arc_of(TI)
    # counter-clockwise order: BO -> (bottom) -> BI -> [cut] -> TI -> (top) -> TO -> (outer) -> BO

    def span(s0, s1):
        return np.mod(s1 - s0, per)

    if not (span(sBO, sBI) < span(sBO, sTI) < span(sBO, sTO)):
        raise ValueError("section_grid: corners out of order on the contour")
    lr = np.linspace(0, 1, nr + 1); lh = np.linspace(0, 1, nh + 1)
    bottom = _at_arc(L, sBO + span(sBO, sBI) * lr)[::-1]  # j = 0 (inner) .. nr (outer)
    top = _at_arc(L, sTI + span(sTI, sTO) * lr)
    outer = _at_arc(L, sTO + span(sTO, sBO) * lh)[::-1]  # k = 0 (bottom) .. nh (top)
    bottom[0] = BI; top[0] = TI
    outer[0] = bottom[-1]; outer[-1] = top[-1]
    inner = BI + lh[:, None] * (TI - BI)
    return coons_patch(bottom, top, inner, outer)


def _signed_area(P: np.ndarray) -> float:
    x, y = P[:, 0], P[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def _station_planes(X, G, loops, axis, n_end, n_blend=0):
    """Centreline points C (nc+1, 3) and plane normals (nc+1, 3) of the stations."""
    nc1 = G.shape[2]
    C = np.array([X[lp].mean(0) for lp in loops])
    a, b = max(n_end - 1, 0), nc1 - max(n_end, 1)
    C[a:b + 1] = _smooth_centreline(C[a:b + 1])
    tan = np.zeros_like(C)
    tan[1:-1] = C[2:] - C[:-2]
    tan[0] = C[1] - C[0]; tan[-1] = C[-1] - C[-2]
    if axis is not None:
        p0, d = (np.asarray(v, float) for v in axis)
        d = d / np.linalg.norm(d)
        ta = np.cross(d[None, :], C - p0)
        ta *= np.sign((ta * tan).sum(1))[:, None]
        tan = ta
    tan /= np.maximum(np.linalg.norm(tan, axis=1, keepdims=True), 1e-12)
    if n_blend > 0:  # near the horn ends the planes turn toward the end caps' planes
        for end, sgn in ((0, 1), (nc1 - 1, -1)):
            Q = X[loops[end]]
            n0 = np.linalg.svd(Q - Q.mean(0))[2][-1]
            if n0 @ tan[end] < 0:
                n0 = -n0
            for k in range(n_blend):
                i = end + sgn * k
                wgt = 1.0 - k / n_blend
                v = (1 - wgt) * tan[i] + wgt * n0
                tan[i] = v / np.linalg.norm(v)
    return C, tan


def _min_quad_sj(P: np.ndarray) -> float:
    """Smallest scaled Jacobian (corner sine) of the quads of a 2-D grid P (m, n, 2)."""
    a = P[:-1, :-1]; b = P[:-1, 1:]; c = P[1:, 1:]; d = P[1:, :-1]
    vals = []
    for p0, p1, p2 in ((a, b, d), (b, c, a), (c, d, b), (d, a, c)):
        u = p1 - p0; v = p2 - p0
        cr = u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]
        nn = np.linalg.norm(u, axis=-1) * np.linalg.norm(v, axis=-1)
        vals.append(cr / np.maximum(nn, 1e-300))
    vals = np.stack(vals)
    return float((vals * np.sign(np.median(vals))).min())  # either orientation of the grid


def _point_in_polygon(p, P) -> bool:
    x, y = p
    xi, yi = P[:, 0], P[:, 1]
    xj, yj = np.roll(xi, -1), np.roll(yi, -1)
    c = ((yi > y) != (yj > y)) & (x < (xj - xi) * (y - yi) / np.where(yj != yi, yj - yi, 1) + xi)
    return bool(c.sum() % 2)


def place_sections(X: np.ndarray, G: np.ndarray, proj, tgt, axis=None, h_cut: float = 0.6,
                   n_end: int = 1, n_blend: int = 0, n_ramp: int = 3,
                   max_width_ratio: float = 1.6, min_section_sj: float = 0.3):
    """Each inner station's nodes re-built on the target's cross-section in its plane.

    Station i (n_end <= i <= n_circ - n_end) gets the plane through its (smoothed, evenly
    re-spaced) centroid containing ``axis`` (or normal to the centreline); the target's
    section in that plane (the closed contour around the station) is meshed by
    :func:`section_grid` (border on the contour, inner rim cut at ``h_cut`` mm thickness, Coons
    interior).  Stations closer to the ends (the horn end caps) keep their nodes.

    Parameters
    ----------
    X : ndarray, shape (n, 3)
        Node positions (mm), boundary nodes projected onto their target parts.
    G : ndarray, int, shape (nh + 1, nr + 1, nc + 1)
        :func:`meniscus_grid`.
    proj : projector with ``groups`` (name -> (node indices, closest-point function))
    tgt : kneeprep.geometry.morph.Surface
        The whole target.
    axis : (point (3,), direction (3,)) or None
        Common axis of the station planes (the template's superior axis after alignment).
    h_cut : float
        Thickness (mm) at which the inner wedge tip is cut.
    n_end : int
        Stations this close to an end keep their nodes (1: only the end caps).

    Returns
    -------
    X : ndarray, shape (n, 3)
    proj : projector
        A copy of ``proj`` whose groups hold the re-built stations' nodes: face nodes slide on
        the whole target, section corners on the polylines through the placed corners, the
        inner-cut nodes on the cut face.
    info : dict
        ``stations_placed``, ``stations_kept`` (failed sections keep their nodes).
    """
    import copy
    from kneeprep.geometry.morph import Polyline, Surface
    X = np.array(X, float)
    nh1, nr1, nc1 = G.shape
    loops = [np.concatenate([G[0, :, i], G[1:, -1, i], G[-1, -2::-1, i], G[-2:0:-1, 0, i]])
             for i in range(nc1)]
    C, tan = _station_planes(X, G, loops, axis, n_end, n_blend)
    placed = np.zeros(nc1, bool)
    Xnew = X.copy()
    for i in range(n_end, nc1 - n_end):
        n = tan[i]
        outer_mid = X[G[:, -1, i]].mean(0); inner_mid = X[G[:, 0, i]].mean(0)
        e_a = inner_mid - outer_mid; e_a = e_a - (e_a @ n) * n
        w = float(np.linalg.norm(e_a))
        if w <= 0:
            continue
        e_a /= w
        e_b = np.cross(n, e_a)
        if (X[G[-1, :, i]].mean(0) - X[G[0, :, i]].mean(0)) @ e_b < 0:
            e_b = -e_b
        S = _contour_2d(tgt, C[i], n, e_a, e_b, radius=3.0 * w)
        best = None
        for lp in _chain_loops(S, tol=1e-7):
            if len(lp) < 6:
                continue
            if _point_in_polygon((0.0, 0.0), lp):
                best = lp; break
            dmin = float(np.linalg.norm(lp, axis=1).min())
            if best is None or dmin < best[0]:
                best = (dmin, lp)
        if best is None:
            continue
        lp = best if isinstance(best, np.ndarray) else best[1]
        try:
            P = section_grid(lp, nr1 - 1, nh1 - 1, h_cut)
        except ValueError:
            continue
        # a plane cutting a horn lengthwise gives a section much wider than the station
        wsec = float(np.ptp(lp[:, 0]))
        if wsec > max_width_ratio * w or _min_quad_sj(P) < min_section_sj:
            continue
        Xnew[G[:, :, i]] = C[i] + P[..., :1] * e_a + P[..., 1:] * e_b
        placed[i] = True
    # weights: 1 on placed stations, ramping down over n_ramp stations toward kept ones
    dist = np.full(nc1, nc1, float)
    kept = np.flatnonzero(~placed)
    if len(kept):
        dist = np.abs(np.arange(nc1)[:, None] - kept[None, :]).min(1).astype(float)
    wgt = np.where(placed, np.minimum(1.0, dist / max(n_ramp, 1)), 0.0)
    Gi = G.transpose(2, 0, 1).reshape(nc1, -1)  # station -> its nodes
    for i in np.flatnonzero(wgt > 0):
        X[Gi[i]] = (1 - wgt[i]) * X[Gi[i]] + wgt[i] * Xnew[Gi[i]]
    info = dict(stations_placed=int(placed.sum()), stations_kept=int(nc1 - placed.sum()),
                weights=np.round(wgt, 3).tolist())
    if not placed.any():
        return X, proj, info
    st = np.flatnonzero(placed)
    face = {  # name -> node indices of the placed stations
        "inferior": G[0, 1:-1, :][:, st].ravel(), "superior": G[-1, 1:-1, :][:, st].ravel(),
        "periphery": G[1:-1, -1, :][:, st].ravel(), "inner_cut": G[1:-1, 0, :][:, st].ravel()}
    corner = {"inferior+inner_cut": (0, 0), "inner_cut+superior": (nh1 - 1, 0),
              "inferior+periphery": (0, nr1 - 1), "periphery+superior": (nh1 - 1, nr1 - 1)}
    moved = np.concatenate(list(face.values()) + [G[k, j, st] for k, j in corner.values()])
    groups = {}
    for key, (idx, fn) in proj.groups.items():
        rest = idx[~np.isin(idx, moved)]
        if len(rest):
            groups[key] = (rest, fn)
    F = G[:, 0, :]
    q = np.stack([F[:-1, :-1], F[:-1, 1:], F[1:, 1:], F[1:, :-1]], -1).reshape(-1, 4)
    cut_face = Surface(X, np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]]))
    for nm in ("inferior", "superior", "periphery"):
        groups[nm + "~section"] = (face[nm], tgt.closest)
    groups["inner_cut"] = (face["inner_cut"], cut_face.closest)
    for nm, (k, j) in corner.items():
        line = G[k, j, :]
        groups[nm + "~section"] = (G[k, j, st], Polyline(X[line[:-1]], X[line[1:]]).closest)
    p2 = copy.copy(proj)
    p2.groups = groups
    p2.fixed = proj.fixed.copy()
    return X, p2, info

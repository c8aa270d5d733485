"""Cross-section placement of a structured meniscus template on its target (experimental).

The meniscus template (:func:`kneeprep.geometry.templates.meniscus_template`) is a structured
(n_circ x n_radial x n_height) block: node (i, j, k) = i circumferential (anterior -> posterior
horn), j radial (inner rim -> periphery), k height (inferior -> superior) has index
``i + (n_circ + 1) * (j + (n_radial + 1) * k)``.  Each circumferential *station* i is a
(n_radial + 1) x (n_height + 1) quad grid whose border runs over the inferior face, the
periphery, the superior face and the inner rim.

Why (docs/meshing.md, session 4): after the "project" fit the stations of the lenhart2015
menisci are far from planar (border nodes up to 4.8 mm off the station's plane with 1-2 mm
between stations: the registration slides the faces' nodes along the arc by different
amounts), so the elements shear circumferentially; the label-based inner-rim strip is a jagged
sliver a few tenths of a mm high at the wedge tip.

:func:`place_sections` re-builds each inner station on the target's own cross-section:

1. the station plane passes through the station's centroid (centroids smoothed and re-spaced
   evenly along the arc) and contains the template's superior axis mapped by the alignment
   (the template's stations are half-planes around that axis; planes through one axis never
   cross inside the meniscus, planes normal to a curved centreline do), optionally turned
   toward the centreline normal or the end-cap normal near the horns;
2. the target's section in that plane (:func:`_contour_2d`, :func:`_chain_loops`) gets a
   structured grid (:func:`section_grid`): inner rim cut where the section is ``h_cut`` thick
   (the wedge tip beyond it is left out), outer corners at the section's support points,
   border nodes evenly along the contour, interior by a Coons patch (:func:`coons_patch`);
3. sections much wider than the station (a plane cutting a horn lengthwise) or with a poor
   2-D grid are rejected; accepted stations are blended into kept ones over ``n_ramp``
   stations.

:func:`rung_planes` (``place_sections(..., rungs=n)``) is another choice of the planes:
rungs between the inner-rim and periphery lines re-spaced evenly by arc length (session 4,
horns; measured, not better).

It is OFF in the morph (``kneeprep.geometry.morph.MENISCUS_STATIONS``): it makes the middle of
the arc clean (no element below scaled Jacobian 0.5 between the horns on the lenhart2015
menisci, against 60-70 before), but no variant tried handled the horns, which set the
minimum and the 1st percentile, and the cut tip costs volume (figures in docs/meshing.md).
"""
from __future__ import annotations

import numpy as np

from kneeprep.errors import MeshError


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


def _smooth_centreline(C: np.ndarray, n_iter: int = 0) -> np.ndarray:
    """Centreline points (m, 3): a few Laplacian sweeps (ends fixed), then even spacing."""
    C = C.copy()
    for _ in range(n_iter):
        C[1:-1] = 0.5 * C[1:-1] + 0.25 * (C[:-2] + C[2:])
    return even_polyline(C)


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


def _chain_loops(S: np.ndarray, tol: float = 1e-6):
    """Closed (or open) polylines from unordered segments S (m, 2, d) whose end points match
    (within ``tol``).  Returns a list of (k, d) point arrays (a closed loop repeats no point)."""
    from kneeprep.geometry.templates import coincident_roots
    m = len(S)
    if m == 0:
        return []
    P = S.reshape(-1, S.shape[-1])
    ends = coincident_roots(P, tol).reshape(m, 2)      # endpoint id: coincident end points united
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


def section_grid(loop: np.ndarray, nr: int, nh: int, h_cut: float, principal: bool = False,
                 spacing: str = "arc", corner_scale: bool = True, n_smooth: int = 0):
    """Structured (nh + 1) x (nr + 1) grid on a meniscus cross-section.

    Parameters
    ----------
    loop : ndarray, shape (k, 2)
        Closed contour of the section in plane coordinates (a = inward radial, b = superior), mm.
    nr, nh : int
        Radial and height cells.
    h_cut : float
        The inner rim is cut where the section is this thick (mm, > 0): the inner side is the
        straight chord there (the wedge tip beyond it is left out).
    principal : bool
        Work in the section's principal axes (the long axis as the radial direction, oriented
        like a) instead of (a, b).
    spacing : {"arc", "vertical"}
        Bottom / top nodes evenly by arc length along the contour between the corners
        ("arc"), or where the lines a = const, evenly spaced from the outer corner to the
        cut, leave the section ("vertical").
    corner_scale : bool
        Outer corners = support points toward the outer diagonals of the section scaled to a
        unit box (True), or toward the 45-degree outer diagonals in mm (False).
    n_smooth : int
        Winslow sweeps of the interior nodes (:func:`winslow_smooth`) after the Coons patch.

    Returns
    -------
    P : ndarray, shape (nh + 1, nr + 1, 2)
        Grid points (k height, j radial) in (a, b): bottom / top nodes on the contour where
        the lines a' = const (radial positions evenly spaced from the outer corner to the cut)
        leave the section, the outer side along the contour between the outer corners (the
        section's support points toward the lower / upper outer diagonal), the inner side the
        chord of the cut; interior by a Coons patch.

    Raises
    ------
    ValueError
        Section thinner than ``h_cut`` everywhere or no usable contour.
    """
    L = np.asarray(loop, float)
    if len(L) < 6 or h_cut <= 0:
        raise ValueError("section_grid: need a contour of >= 6 points and h_cut > 0")
    R = np.eye(2)
    if principal:
        c0 = L.mean(0)
        ev = np.linalg.svd(L - c0, full_matrices=False)[2]
        e1 = ev[0] * (1 if ev[0, 0] >= 0 else -1)
        e2 = np.array([-e1[1], e1[0]])
        if e2[1] < 0:
            e2 = -e2
        R = np.stack([e1, e2])  # rows: new axes in (a, b)
    M = L @ R.T
    if _signed_area(M) < 0:
        M = M[::-1]
    a, b = M[:, 0], M[:, 1]
    segs = np.stack([M, np.roll(M, -1, axis=0)], 1)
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
    a_cut = lo
    b0, b1 = _span_at(segs, a_cut)
    BI = np.array([a_cut, b0]); TI = np.array([a_cut, b1])
    if corner_scale:
        W = max(a_hi - a_lo, 1e-9); H = max(float(b.max() - b.min()), 1e-9)
        u = (a - a_lo) / W; v = (b - b.min()) / H
    else:  # support points toward the 45-degree outer diagonals (mm)
        u = a; v = b
    iBO = int(np.argmin(u + v)); iTO = int(np.argmin(u - v))
    BO, TO = M[iBO], M[iTO]
    if not (BO[0] < a_cut and TO[0] < a_cut and TO[1] > BO[1]):
        raise ValueError("section_grid: outer corners not outside the cut")
    lr = np.linspace(0, 1, nr + 1)
    d = _arc(M); per = d[-1]
    sBO, sTO = d[iBO], d[iTO]
    if spacing == "vertical":
        bottom = np.empty((nr + 1, 2)); top = np.empty((nr + 1, 2))
        for j in range(nr + 1):
            ab = a_cut + (BO[0] - a_cut) * lr[j]; at = a_cut + (TO[0] - a_cut) * lr[j]
            spb = _span_at(segs, ab); spt = _span_at(segs, at)
            if spb is None or spt is None:
                raise ValueError("section_grid: a radial line misses the section")
            bottom[j] = (ab, spb[0]); top[j] = (at, spt[1])
    else:
        def arc_of(p):  # arc length of the contour point closest to p
            ab = segs[:, 1] - segs[:, 0]
            t = np.clip(((p - segs[:, 0]) * ab).sum(1) / np.maximum((ab * ab).sum(1), 1e-300),
                        0, 1)
            q = segs[:, 0] + t[:, None] * ab
            k = int(np.argmin(np.linalg.norm(q - p, axis=1)))
            return d[k] + t[k] * (d[k + 1] - d[k])
        sBI, sTI = arc_of(BI), arc_of(TI)
        if not (np.mod(sBI - sBO, per) < np.mod(sTI - sBO, per) < np.mod(sTO - sBO, per)):
            raise ValueError("section_grid: corners out of order on the contour")
        bottom = _at_arc(M, sBO + np.mod(sBI - sBO, per) * lr)[::-1]  # j = 0 inner .. nr outer
        top = _at_arc(M, sTI + np.mod(sTO - sTI, per) * lr)
    bottom[0] = BI; top[0] = TI; bottom[-1] = BO; top[-1] = TO
    lh = np.linspace(0, 1, nh + 1)
    # outer side: the contour from TO on to BO through the outer end
    outer = _at_arc(M, sTO + np.mod(sBO - sTO, per) * lh)[::-1]  # k = 0 (BO) .. nh (TO)
    outer[0] = BO; outer[-1] = TO
    inner = BI + lh[:, None] * (TI - BI)
    P = coons_patch(bottom, top, inner, outer)
    P = winslow_smooth(P, n_smooth)
    return P @ R  # back to (a, b)


def winslow_smooth(P: np.ndarray, n_iter: int) -> np.ndarray:
    """Interior nodes of a structured 2-D grid P (m, n, 2) moved by ``n_iter`` Jacobi sweeps of
    the Winslow (inverse-Laplace) equations alpha x_ss - 2 beta x_st + gamma x_tt = 0 with the
    border fixed (Thompson, Warsi & Mastin 1985, Numerical Grid Generation, ch. 6); spreads
    the lines of a skewed transfinite grid evenly without letting them cross on convex
    domains."""
    P = np.array(P, float)
    for _ in range(n_iter):
        xs = 0.5 * (P[1:-1, 2:] - P[1:-1, :-2])    # d/dj
        xt = 0.5 * (P[2:, 1:-1] - P[:-2, 1:-1])    # d/dk
        alpha = (xt * xt).sum(-1); gamma = (xs * xs).sum(-1); beta = (xs * xt).sum(-1)
        cross = P[2:, 2:] - P[2:, :-2] - P[:-2, 2:] + P[:-2, :-2]
        num = (alpha[..., None] * (P[1:-1, 2:] + P[1:-1, :-2])
               + gamma[..., None] * (P[2:, 1:-1] + P[:-2, 1:-1])
               - 0.5 * beta[..., None] * cross)
        den = 2.0 * (alpha + gamma)[..., None]
        P[1:-1, 1:-1] = num / np.maximum(den, 1e-300)
    return P


def _signed_area(P: np.ndarray) -> float:
    x, y = P[:, 0], P[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def _station_planes(X, G, loops, axis, n_end, n_blend=0, end_normals=None,
                    end_mode="cap"):
    """Centreline points C (nc+1, 3) and plane normals (nc+1, 3) of the stations."""
    nc1 = G.shape[2]
    C = np.array([X[lp].mean(0) for lp in loops])
    a, b = max(n_end - 1, 0), nc1 - max(n_end, 1)
    C[a:b + 1] = _smooth_centreline(C[a:b + 1])
    tan = np.zeros_like(C)
    tan[1:-1] = C[2:] - C[:-2]
    tan[0] = C[1] - C[0]; tan[-1] = C[-1] - C[-2]
    tan /= np.maximum(np.linalg.norm(tan, axis=1, keepdims=True), 1e-12)
    tc = tan.copy()  # centreline tangents
    if axis is not None:
        p0, d = (np.asarray(v, float) for v in axis)
        d = d / np.linalg.norm(d)
        ta = np.cross(d[None, :], C - p0)
        ta *= np.sign((ta * tan).sum(1))[:, None]
        tan = ta
    tan /= np.maximum(np.linalg.norm(tan, axis=1, keepdims=True), 1e-12)
    if n_blend > 0 and end_mode == "fit":  # toward each station's own best-fit plane
        for end, sgn in ((0, 1), (nc1 - 1, -1)):
            for k in range(n_blend):
                i = end + sgn * k
                Q = X[G[:, :, i].ravel()]
                nf = np.linalg.svd(Q - Q.mean(0), full_matrices=False)[2][-1]
                if nf @ tan[i] < 0:
                    nf = -nf
                wgt = 1.0 - k / n_blend
                v = (1 - wgt) * tan[i] + wgt * nf
                tan[i] = v / np.linalg.norm(v)
    elif n_blend > 0 and end_mode == "centreline":
        for end, sgn in ((0, 1), (nc1 - 1, -1)):
            for k in range(n_blend):
                i = end + sgn * k
                wgt = 1.0 - k / n_blend
                v = (1 - wgt) * tan[i] + wgt * tc[i]
                tan[i] = v / np.linalg.norm(v)
    elif n_blend > 0:  # near the horn ends the planes turn toward the end caps' planes
        for end, sgn in ((0, 1), (nc1 - 1, -1)):
            if end_normals is not None and end_normals[0 if end == 0 else 1] is not None:
                n0 = np.asarray(end_normals[0 if end == 0 else 1], float)
            else:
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


def rung_planes(inner: np.ndarray, outer: np.ndarray, up: np.ndarray, n_smooth: int = 0):
    """Station planes as rungs between the inner-rim and periphery curves.

    Both curves are re-parametrised by arc length (:func:`even_polyline`, after ``n_smooth``
    Laplacian sweeps with the ends fixed); station i is the plane through the i-th evenly
    spaced inner point I_i and outer point O_i that contains the direction ``up``.  Where the
    horn curls, the inner rim is shorter than the periphery: the rungs then fan out at the
    periphery and stay evenly spaced along both rims, instead of converging at the inner
    edge as the radial planes of the template do.

    Parameters
    ----------
    inner, outer : ndarray, shape (m, 3)
        Points along the inner rim and the periphery, one per station, in arc order (mm).
    up : ndarray, shape (3,)
        Direction every plane contains (the superior axis).
    n_smooth : int
        Laplacian sweeps of both curves before the re-spacing.

    Returns
    -------
    C : ndarray, shape (m, 3)
        Rung mid-points 0.5 (I_i + O_i) (mm).
    N : ndarray, shape (m, 3)
        Unit plane normals, oriented along the arc (N_i . (C_{i+1} - C_{i-1}) > 0).

    Raises
    ------
    ValueError
        Shapes differ, fewer than 3 stations, or a rung parallel to ``up``.
    """
    I = np.array(inner, float); O = np.array(outer, float)
    if I.shape != O.shape or I.ndim != 2 or I.shape[1] != 3 or len(I) < 3:
        raise ValueError(f"rung_planes: inner {I.shape} and outer {O.shape} must both be (m >= 3, 3)")
    d = np.asarray(up, float); d = d / np.linalg.norm(d)
    for P in (I, O):
        for _ in range(n_smooth):
            P[1:-1] = 0.5 * P[1:-1] + 0.25 * (P[:-2] + P[2:])
    I = even_polyline(I); O = even_polyline(O)
    C = 0.5 * (I + O)
    N = np.cross(d[None, :], O - I)
    nn = np.linalg.norm(N, axis=1)
    if (nn <= 1e-12 * np.maximum(np.linalg.norm(O - I, axis=1), 1e-300)).any():
        raise ValueError("rung_planes: a rung is parallel to the up direction")
    N /= nn[:, None]
    tg = np.zeros_like(C); tg[1:-1] = C[2:] - C[:-2]; tg[0] = C[1] - C[0]; tg[-1] = C[-1] - C[-2]
    N *= np.where((N * tg).sum(1) < 0, -1.0, 1.0)[:, None]
    return C, N


def _layer_elements(G, i):
    """Hex8 connectivity (n_height * n_radial, 8) of the element layer between stations i and
    i + 1 (the template's node order)."""
    a = G[:-1, :-1, i]; b = G[:-1, :-1, i + 1]; c = G[:-1, 1:, i + 1]; d = G[:-1, 1:, i]
    e = G[1:, :-1, i]; f = G[1:, :-1, i + 1]; g = G[1:, 1:, i + 1]; h = G[1:, 1:, i]
    return np.stack([a, b, c, d, e, f, g, h], -1).reshape(-1, 8)


def _end_normals(proj):
    """Area-weighted mean outward normals (3,) of the target's anterior / posterior horn-end
    parts (None where the projector has no such part)."""
    out = []
    topo = getattr(proj, "topo", None)
    for nm in ("anterior_horn_end", "posterior_horn_end"):
        k = topo.parts.index(nm) if topo is not None and nm in topo.parts else None
        ps = proj.part_surf.get(k) if k is not None else None
        if ps is None:
            out.append(None); continue
        tri = ps.v[ps.f]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]).sum(0)
        out.append(n / np.linalg.norm(n) if np.linalg.norm(n) > 0 else None)
    return out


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
                   max_width_ratio: float = 1.6, min_section_sj: float = 0.3,
                   end_mode: str = "cap", end_caps: bool = False, principal: bool = False,
                   spacing: str = "arc", corner_scale: bool = True, n_smooth2d: int = 0,
                   guard: bool = False, rungs: int = 0, rung_smooth: int = 0):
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
    n_blend, end_mode : int, {"cap", "centreline", "fit"}
        Over the last ``n_blend`` stations at each end the plane normal turns toward the
        end cap's mean normal, the centreline tangent or the station's best-fit normal.
    n_ramp : int
        Re-built stations next to kept ones are blended in over this many stations.
    max_width_ratio, min_section_sj : float
        A section wider than this times the station, or whose 2-D grid has a smaller
        corner sine, is rejected (the station keeps its nodes).
    end_caps : bool
        An end cap takes its neighbour's re-built grid (moved onto the target) when that
        raises the minimum scaled Jacobian of the layer between them.
    principal, spacing, corner_scale, n_smooth2d
        Passed to :func:`section_grid`.
    guard : bool
        Instead of the ramp: all re-built stations in, then the stations next to an element
        layer whose minimum scaled Jacobian fell below min(before, 0.5) go back, until none.
    rungs, rung_smooth : int
        Over the last ``rungs`` stations at each end (-1: every station) the planes are the
        rungs between the evenly re-spaced inner-rim and periphery lines
        (:func:`rung_planes`, curves smoothed ``rung_smooth`` times), blended linearly
        into the other planes over those stations; needs ``axis``.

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

    from kneeprep.geometry.morph import Polyline, Surface, _scaled_jacobian
    X = np.array(X, float)
    nh1, nr1, nc1 = G.shape
    loops = [np.concatenate([G[0, :, i], G[1:, -1, i], G[-1, -2::-1, i], G[-2:0:-1, 0, i]])
             for i in range(nc1)]
    C, tan = _station_planes(X, G, loops, axis, n_end, n_blend, _end_normals(proj), end_mode)
    if rungs and axis is not None:
        Cr, Nr = rung_planes(X[G[:, 0, :]].mean(0), X[G[:, -1, :]].mean(0), axis[1], rung_smooth)
        idx = np.arange(nc1)
        de = np.minimum(idx, nc1 - 1 - idx).astype(float)
        wr = np.ones(nc1) if rungs < 0 else np.clip(1.0 - de / rungs, 0.0, 1.0)
        C = (1 - wr)[:, None] * C + wr[:, None] * Cr
        tan = (1 - wr)[:, None] * tan + wr[:, None] * Nr
        tan /= np.linalg.norm(tan, axis=1, keepdims=True)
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
        if axis is not None:  # height measured along the (mapped) superior axis
            d = np.asarray(axis[1], float)
            e_b = d - (d @ n) * n
            e_b /= np.linalg.norm(e_b)
            e_a = np.cross(e_b, n)
            if e_a @ (inner_mid - outer_mid) < 0:
                e_a = -e_a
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
            P = section_grid(lp, nr1 - 1, nh1 - 1, h_cut, principal, spacing, corner_scale,
                             n_smooth2d)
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
    if guard:
        # greedy, station by station: a re-built station is taken only if the elements of
        # its two layers do not get a lower minimum scaled Jacobian (so nothing gets worse
        # locally); the transitions need no ramp then
        lay = [_layer_elements(G, i) for i in range(nc1 - 1)]
        if np.median(_scaled_jacobian(X, lay[nc1 // 2])) < 0:
            lay = [el[:, [0, 3, 2, 1, 4, 7, 6, 5]] for el in lay]

        def local(Y, i):
            el = np.concatenate([lay[k] for k in (i - 1, i) if 0 <= k < nc1 - 1])
            return float(_scaled_jacobian(Y, el).min())
        # all re-built stations in, then stations next to a layer that got worse (its
        # minimum below min(before, 0.5)) go back, until no layer is worse
        X0 = X.copy()
        before = np.array([_scaled_jacobian(X0, el).min() for el in lay])
        on = placed.copy()
        for _ in range(nc1):
            Y = X0.copy()
            for i in np.flatnonzero(on):
                Y[Gi[i]] = Xnew[Gi[i]]
            after = np.array([_scaled_jacobian(Y, el).min() for el in lay])
            worse = np.flatnonzero((after < np.minimum(before, 0.5)) & (after < before - 1e-9))
            back = np.unique(np.r_[worse, worse + 1])
            back = back[on[back]]
            if len(back) == 0:
                break
            on[back] = False
        X = Y
        placed = on
        wgt = on.astype(float)
    else:
        for i in np.flatnonzero(wgt > 0):
            X[Gi[i]] = (1 - wgt[i]) * X[Gi[i]] + wgt[i] * Xnew[Gi[i]]
    caps = []
    if end_caps:  # an end cap copies its neighbour station's grid, moved onto the target
        for e, nb in ((0, 1), (nc1 - 1, nc1 - 2)):
            if wgt[nb] <= 0:
                continue
            Y = X[Gi[nb]] + (X[Gi[e]].mean(0) - X[Gi[nb]].mean(0))
            Y = tgt.closest(Y)[0]
            Xc = X.copy(); Xc[Gi[e]] = Y
            el = _layer_elements(G, min(e, nb))
            if np.median(_scaled_jacobian(X, el)) < 0:  # mirrored template: other node order
                el = el[:, [0, 3, 2, 1, 4, 7, 6, 5]]
            if _scaled_jacobian(Xc, el).min() > _scaled_jacobian(X, el).min():
                X = Xc; caps.append(e)
    info = dict(stations_placed=int(placed.sum()), stations_kept=int(nc1 - placed.sum()),
                weights=np.round(wgt, 3).tolist(), end_caps_copied=caps)
    if not placed.any():
        return X, proj, info
    st = np.flatnonzero(placed)
    if caps:
        st = np.union1d(st, caps)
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


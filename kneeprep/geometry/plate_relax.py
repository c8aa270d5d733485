"""In-plane relaxation of a plate template's articular face on an open articular sheet.

A tibial or patellar plate template slid onto an open articular sheet (lenhart2015 plates: the
articular surface only, plus the subchondral bone) keeps the in-plane layout that the
registration and closest-point sliding give it; near the rim that layout is stretched 2-4x
(rim nodes bunched on one stretch of the sheet's boundary and pulled apart on another, a
narrow bay of the trimmed boundary drawing rim nodes in).  Here the articular face is laid out
again on the sheet:

1. :func:`sheet_rim_loop`: the sheet's boundary (the rim sliver thinner than ``rim_thickness``
   already cut off) as one clean closed curve: the longest boundary walk, necks narrower than
   ``neck`` cut (each where the smoothed walk has its longest detour, so vertex noise does not
   flip the cut between two near-equal candidates: :func:`cut_necks_smoothed`), the zigzag
   smoothed (:mod:`kneeprep.geometry.rimline`), put back on the whole sheet (a bay whose mouth
   is cut is bridged on the sheet itself);
2. the rim nodes are placed on that curve in their cyclic order by an order-keeping
   correspondence evened out toward arc-length spacing
   (:func:`kneeprep.geometry.rimline.place_on_loop`);
3. the sheet is a height field over its mean plane (checked: every face normal farther than
   ``rim_band`` from the rim within ``fold_tilt`` of the plane normal; a rim that curls over
   may fold), so that plane is a one-to-one 2D parametrisation of it; the interior nodes'
   plane coordinates are the discrete harmonic map with the rim nodes fixed, with mean value
   weights of the template's own face layout (Floater 2003, Comput. Aided Geom. Des. 20:19-27:
   positive, and they reproduce linear maps, so a target outline that is an affine image of
   the template outline gives the affine image of the template's layout;
   :func:`mean_value_weights`, :func:`harmonic_fill`); optionally re-weighted a few rounds by
   the squared plane-to-sheet stretch of the edges stretched more than
   :data:`METRIC_MIN_STRETCH` (a curled rim: the edges come out even on the sheet, not in the
   plane);
4. each node goes back onto the sheet along the plane normal (:func:`lift_to_sheet`).

The columns (deep nodes on the bone, inner layers) are then rebuilt by the column fit of
:mod:`kneeprep.geometry.morph` as before.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp


#: The metric re-weighting (``n_metric``) touches only the edges stretched more than this from
#: the plane to the sheet (a rim curling over); flatter edges keep their weights.
METRIC_MIN_STRETCH = 1.5

#: The rim curve is moved inward where the sheet under it is thinner than this fraction of the
#: trim thickness (:func:`thicken_loop`): a neck cut bridges a bay across thin cartilage
#: (lenhart2015 medial tibial: 0.07 mm at the mouth of its posterior-medial slit with the trim at
#: 0.32 mm; a rim node that lands there makes a 0.18 mm rim column, AR 17; 0.8 measured: the
#: same quality, 0.1-0.2 points of volume less); 0 = off.
RIM_MIN_THICKNESS_FRAC = 0.6

#: Necks of the open-plate rim curve are looked for on the boundary walk smoothed by a Gaussian
#: of this fraction of ``sigma`` (:func:`sheet_rim_loop`); 0 = on the raw walk (before session 7).
NECK_PRESMOOTH = 0.5


def plane_frame(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean plane of a triangle sheet.

    Parameters
    ----------
    v : (n, 3) float
        Vertices, mm.
    f : (m, 3) int
        Triangles.

    Returns
    -------
    c : (3,) float
        Area-weighted centroid, mm.
    B : (2, 3) float
        Orthonormal in-plane axes (rows).
    nrm : (3,) float
        Unit plane normal: the direction of the area-weighted sum of the face normals.
    """
    a, b, cc = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    fn = np.cross(b - a, cc - a)  # 2 x area x unit normal
    s = fn.sum(0)
    ns = np.linalg.norm(s)
    if ns <= 1e-300:
        raise ValueError("plane_frame: the sheet has no mean normal (closed or degenerate)")
    nrm = s / ns
    w = np.linalg.norm(fn, axis=1)
    c = ((a + b + cc) / 3.0 * w[:, None]).sum(0) / max(w.sum(), 1e-300)
    e1 = np.cross(nrm, [1.0, 0.0, 0.0])
    if np.linalg.norm(e1) < 0.5:
        e1 = np.cross(nrm, [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(nrm, e1)
    return c, np.stack([e1, e2]), nrm


def max_tilt_deg(v: np.ndarray, f: np.ndarray, nrm: np.ndarray) -> float:
    """Largest angle [deg] between a face normal of the sheet and ``nrm`` (90+ = the sheet
    folds over itself seen along ``nrm``: not a height field)."""
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    fn = np.cross(b - a, c - a)
    ln = np.linalg.norm(fn, axis=1)
    ok = ln > 1e-300
    cos = (fn[ok] @ nrm) / ln[ok]
    return float(np.degrees(np.arccos(np.clip(cos.min(), -1.0, 1.0)))) if ok.any() else 0.0


def mean_value_weights(uv: np.ndarray, edges: np.ndarray) -> sp.csr_matrix:
    """Mean value coordinates of every node of a planar graph with respect to its neighbours.

    Parameters
    ----------
    uv : (n, 2) float
        Node positions (the template face's own layout in its plane), mm.
    edges : (k, 2) int
        Undirected edges (each once).

    Returns
    -------
    scipy.sparse.csr_matrix (n, n)
        Row i: w_ij = (tan(a_(j-1)/2) + tan(a_j/2)) / |uv_j - uv_i| over the neighbours j in
        angular order (a_j = angle at node i between neighbours j and j+1), normalised to sum
        1; sum_j w_ij uv_j = uv_i for a node whose neighbours surround it (a star-shaped
        1-ring, Floater 2003).  Nodes with fewer than 2 neighbours have an empty row.
    """
    n = len(uv)
    e = np.asarray(edges, np.int64)
    a = np.r_[e[:, 0], e[:, 1]]; b = np.r_[e[:, 1], e[:, 0]]
    order = np.lexsort((b, a))
    a, b = a[order], b[order]
    start = np.searchsorted(a, np.arange(n + 1))
    rows, cols, vals = [], [], []
    for i in range(n):
        nb = b[start[i]:start[i + 1]]
        if len(nb) < 2:
            continue
        d = uv[nb] - uv[i]
        r = np.linalg.norm(d, axis=1)
        ang = np.arctan2(d[:, 1], d[:, 0])
        k = np.argsort(ang)
        nb, d, r, ang = nb[k], d[k], r[k], ang[k]
        gap = np.diff(np.r_[ang, ang[0] + 2 * np.pi])  # angle from neighbour j to j+1
        t = np.tan(0.5 * np.clip(gap, 0.0, np.pi - 1e-6))
        w = (t + np.roll(t, 1)) / np.maximum(r, 1e-300)
        if np.any(gap >= np.pi - 1e-9):  # boundary-like node (not surrounded): plain 1 / r
            w = 1.0 / np.maximum(r, 1e-300)
        w = np.maximum(w, 0.0)
        rows.append(np.full(len(nb), i)); cols.append(nb); vals.append(w / w.sum())
    if not rows:
        return sp.csr_matrix((n, n))
    return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                         shape=(n, n))


def harmonic_fill(W: sp.csr_matrix, uv: np.ndarray, fixed: np.ndarray) -> np.ndarray:
    """Positions of the free nodes solving uv_i = sum_j W_ij uv_j, the fixed ones given.

    Parameters
    ----------
    W : (n, n) sparse
        Row-stochastic weights (:func:`mean_value_weights`).
    uv : (n, d) float
        Positions; the rows of ``fixed`` nodes are used, the others are replaced.
    fixed : (n,) bool
        Boundary (fixed) nodes.

    Returns
    -------
    (n, d) float
    """
    from scipy.sparse.linalg import spsolve
    fixed = np.asarray(fixed, bool)
    free = np.flatnonzero(~fixed); fx = np.flatnonzero(fixed)
    out = np.array(uv, float, copy=True)
    if len(free) == 0:
        return out
    W = sp.csr_matrix(W)
    A = (sp.identity(len(free), format="csr") - W[free][:, free]).tocsc()
    rhs = W[free][:, fx] @ out[fx]
    sol = spsolve(A, rhs)
    out[free] = sol.reshape(len(free), -1)
    return out


def lift_to_sheet(uv_q: np.ndarray, uv_s: np.ndarray, v: np.ndarray, f: np.ndarray,
                  closest=None) -> tuple[np.ndarray, np.ndarray]:
    """Sheet points above plane coordinates.

    Parameters
    ----------
    uv_q : (p, 2) float
        Query points in the plane, mm.
    uv_s : (n, 2) float
        The sheet's vertices in the plane (projected), mm.
    v : (n, 3) float, f : (m, 3) int
        The sheet (a height field over the plane).
    closest : callable or None
        ``closest(p) -> (q, ...)``: used for query points outside the projected sheet (their
        clamped point is moved onto the sheet by it).

    Returns
    -------
    pts : (p, 3) float
        The sheet point above each query point (barycentric in the triangle containing it).
    outside : (p,) bool
        Query points not inside any projected triangle (clamped).
    """
    from kneeprep.geometry.param2d import locate
    fi, bary, score = locate(uv_s, f, uv_q)
    pts = np.einsum("pk,pkd->pd", bary, v[f[fi]])
    outside = score < -1e-9
    if closest is not None and outside.any():
        pts[outside] = closest(pts[outside])[0]
    return pts, outside


def sheet_rim_loop(sheet, neck: float, sigma: float, onto=None, ds: float = 0.1):
    """The clean rim curve of an open sheet.

    Parameters
    ----------
    sheet : kneeprep.geometry.morph.Surface
        The sheet whose boundary is the rim (e.g. the articular sheet with its thin rim
        sliver cut off), mm.
    neck, sigma : float
        Neck width cut and Gaussian smoothing width [mm] (:func:`kneeprep.geometry.rimline.
        rim_loop_points`); with :data:`NECK_PRESMOOTH` > 0 each neck's cut is chosen on the
        walk smoothed by ``NECK_PRESMOOTH * sigma`` (:func:`cut_necks_smoothed`).
    onto : callable or None
        Puts the curve's points back on a surface (default: the sheet's ``closest``).
    ds : float
        Sampling of the curve [mm].

    Returns
    -------
    loop : kneeprep.geometry.rimline.RimLoop
    info : dict
        ``rim_loop_points`` info (raw and final length, necks cut; ``presmooth_mm``).
    """
    from kneeprep.geometry.rimline import RimLoop, rim_loop_points, smooth_closed
    be = sheet.boundary_edges()
    if len(be) < 3:
        raise ValueError("sheet_rim_loop: the sheet has no boundary")
    onto = onto if onto is not None else sheet.closest
    pre = NECK_PRESMOOTH * sigma
    if neck <= 0 or pre <= 0:
        pts, info, _ = rim_loop_points(sheet.v, be, ds, neck, sigma, onto=onto)
        return RimLoop(pts), info
    # the necks of the raw boundary walk, each cut where the walk smoothed by ``pre`` has its
    # longest detour: on the raw zigzag two cuts a few tenths of a mm of arc apart can both be
    # the longest detour, and 1e-3 mm of vertex noise picks one or the other
    raw, info, _ = rim_loop_points(sheet.v, be, ds, 0.0, 0.0)
    pts, cut = cut_necks_smoothed(raw, neck, pre)  # raw: resampled every ~ds already
    pts = onto(smooth_closed(_resample(pts, ds), sigma))[0]
    info.update(cut_mm=[round(c, 2) for c in cut], length_mm=float(RimLoop(pts).length),
                presmooth_mm=pre)
    return RimLoop(pts), info


def cut_necks_smoothed(pts: np.ndarray, neck: float, sigma: float,
                       max_cuts: int = 200) -> tuple[np.ndarray, list[float]]:
    """:func:`kneeprep.geometry.rimline.cut_necks` with each cut chosen on a smoothed copy.

    The necks are the same as ``cut_necks`` finds (two points of the curve closer than
    ``neck`` whose arc distance exceeds ``NECK_ARC * neck``), but among them the cut drops the
    longest detour as measured on the curve smoothed by a Gaussian of ``sigma`` mm (the same
    samples), so a zigzag tooth of the raw curve does not decide where the cut goes.

    Parameters
    ----------
    pts : (k, 3) float
        Closed curve, densely and evenly sampled, mm.
    neck, sigma : float
        Neck width and smoothing width [mm] (``sigma`` > 0).
    max_cuts : int
        At most this many cuts.

    Returns
    -------
    pts : (j, 3) float
        The curve without the detours (raw points).
    cut : list of float
        Arc length [mm] of the raw curve dropped at each cut.
    """
    from kneeprep.geometry.rimline import NECK_ARC, cut_necks
    if neck <= 0 or sigma <= 0:
        raise ValueError(f"cut_necks_smoothed: neck={neck}, sigma={sigma}; expected > 0")
    return cut_necks(pts, neck, NECK_ARC, max_cuts, rank_sigma=sigma)


def _resample(pts: np.ndarray, ds: float) -> np.ndarray:
    """Points of the closed curve ``pts`` (k, 3) evenly every ~``ds`` mm of arc."""
    from kneeprep.geometry.rimline import RimLoop
    lp = RimLoop(pts)
    return lp.point(np.linspace(0.0, 1.0, max(8, int(np.ceil(lp.length / ds))), endpoint=False))


def thicken_loop(loop, sheet, thickness, t_min: float, max_shift: float = 3.0,
                 step: float = 0.1, sigma: float = 0.5):
    """The rim curve moved inward where the sheet under it is thinner than ``t_min``.

    Parameters
    ----------
    loop : kneeprep.geometry.rimline.RimLoop
        The rim curve (on the sheet, sampled finely), mm.
    sheet : kneeprep.geometry.morph.Surface
        The sheet the curve lies on (its mean plane gives the inward direction; moved points
        are put back on it by closest points), mm.
    thickness : callable
        ``thickness(p (k, 3)) -> (k,)`` cartilage thickness [mm] at sheet points (e.g. the
        distance to the bone).
    t_min : float
        Thickness [mm] the curve must have under it.
    max_shift, step : float
        Largest inward shift and its increment [mm]; a point not thick enough within
        ``max_shift`` keeps its place (counted in ``n_unresolved``).
    sigma : float
        The shifts are spread along the curve (running maximum over +-``sigma`` of arc, then
        a Gaussian of ``sigma``), so the curve stays smooth.

    Returns
    -------
    loop : RimLoop
        The moved curve (the input itself when no point is thinner than ``t_min``).
    info : dict
        ``n_thin`` points thinner than ``t_min``, ``min_thickness_mm`` before and after,
        ``max_shift_mm``, ``n_unresolved``.
    """
    from scipy.ndimage import gaussian_filter1d, maximum_filter1d

    from kneeprep.geometry.rimline import RimLoop
    if t_min <= 0 or step <= 0 or max_shift < step or sigma < 0:
        raise ValueError(f"thicken_loop: t_min={t_min}, step={step}, max_shift={max_shift}, "
                         f"sigma={sigma}; expected t_min > 0, 0 < step <= max_shift, sigma >= 0")
    P = loop.pts
    th = np.asarray(thickness(P), float)
    thin = th < t_min
    info = dict(n_thin=int(thin.sum()), min_thickness_mm=round(float(th.min()), 3))
    if not thin.any():
        return loop, info
    c, B, _ = plane_frame(sheet.v, sheet.f)
    uv = (P - c) @ B.T
    area = 0.5 * np.sum(uv[:, 0] * np.roll(uv[:, 1], -1) - np.roll(uv[:, 0], -1) * uv[:, 1])
    tan = np.roll(uv, -1, axis=0) - np.roll(uv, 1, axis=0)
    tan /= np.maximum(np.linalg.norm(tan, axis=1, keepdims=True), 1e-300)
    # the left normal of a counter-clockwise polygon points inside
    inward = (np.stack([-tan[:, 1], tan[:, 0]], axis=1) * np.sign(area)) @ B
    shift = np.zeros(len(P))
    todo = np.flatnonzero(thin)
    for sh in np.arange(step, max_shift + 1e-9, step):
        if not len(todo):
            break
        q = sheet.closest(P[todo] + sh * inward[todo])[0]
        ok = np.asarray(thickness(q), float) >= t_min
        shift[todo[ok]] = sh
        todo = todo[~ok]
    ds = loop.length / len(P)
    w = max(1, int(round(sigma / ds)))
    spread = maximum_filter1d(shift, size=2 * w + 1, mode="wrap")
    if sigma > 0:
        spread = gaussian_filter1d(spread, sigma / ds, mode="wrap")
    spread = np.maximum(spread, shift)
    out = P.copy()
    mv = spread > 0
    out[mv] = sheet.closest(P[mv] + spread[mv, None] * inward[mv])[0]
    info.update(max_shift_mm=round(float(spread.max()), 3), n_unresolved=int(len(todo)),
                min_thickness_after_mm=round(float(np.asarray(thickness(out), float).min()), 3))
    return RimLoop(out), info


def _inside_polygon(p: np.ndarray, poly: np.ndarray, chunk: int = 256) -> np.ndarray:
    """(k,) bool: points p (k, 2) inside the closed polygon poly (m, 2) (even-odd rule; points
    in chunks so the (chunk, m) work arrays stay small)."""
    x1, y1 = poly[:, 0][None, :], poly[:, 1][None, :]
    x2, y2 = np.roll(poly[:, 0], -1)[None, :], np.roll(poly[:, 1], -1)[None, :]
    dy = np.where(y2 != y1, y2 - y1, 1e-300)
    out = np.zeros(len(p), bool)
    for i in range(0, len(p), chunk):
        x, y = p[i:i + chunk, 0][:, None], p[i:i + chunk, 1][:, None]
        cross = (y1 > y) != (y2 > y)
        xi = x1 + (y - y1) * (x2 - x1) / dy
        out[i:i + chunk] = (cross & (x < xi)).sum(1) % 2 == 1
    return out


def _grade_rim_row(uv0: np.ndarray, edges: np.ndarray, rim: np.ndarray,
                   frac: float) -> np.ndarray:
    """The layout uv0 (n, 2) with the first row of nodes inside the rim (``rim`` node indices)
    moved toward their rim neighbour so the rim cells' width across the rim is ``frac`` x the
    template's; the second row keeps its place (the next cells widen)."""
    isrim = np.zeros(len(uv0), bool); isrim[rim] = True
    e = np.asarray(edges, np.int64)
    m = isrim[e[:, 0]] ^ isrim[e[:, 1]]
    a = np.where(isrim[e[m, 0]], e[m, 0], e[m, 1])  # rim end
    b = np.where(isrim[e[m, 0]], e[m, 1], e[m, 0])  # inner end
    out = uv0.copy()
    cnt = np.bincount(b, minlength=len(uv0))
    tgt = np.zeros_like(uv0)
    np.add.at(tgt, b, uv0[a] + frac * (uv0[b] - uv0[a]))
    one = cnt > 0
    out[one] = tgt[one] / cnt[one, None]
    return out


def quad_orientation(uv: np.ndarray, quads: np.ndarray) -> np.ndarray:
    """(q,) signed area of each quad (q, 4) of a planar layout uv (n, 2) at its worst corner
    (the smallest of the four corner cross products): > 0 everywhere = no fold."""
    P = uv[quads]
    out = np.full(len(quads), np.inf)
    for k in range(4):
        a = P[:, (k + 1) % 4] - P[:, k]; b = P[:, (k - 1) % 4] - P[:, k]
        out = np.minimum(out, a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])
    return out


def relax_face_on_sheet(P: np.ndarray, rim_order: np.ndarray, X0: np.ndarray,
                        edges: np.ndarray, quads: np.ndarray, sheet, loop, n_even: int = 20,
                        max_tilt: float = 80.0, rim_band: float = 1.5,
                        rim_cell: float = 1.0, n_metric: int = 0,
                        fold_tilt: float = 85.0) -> tuple[np.ndarray | None, dict]:
    """Lay a plate's top face out again on an open sheet (module docstring, steps 2-4).

    Parameters
    ----------
    P : (k, 3) float
        Current top-face node positions (after the registration), mm.
    rim_order : (r,) int
        Indices into P of the rim nodes in their cyclic order round the face.
    X0 : (k, 3) float
        The same nodes in the template (its own layout), mm.
    edges : (e, 2) int
        Face edges (indices into P).
    quads : (q, 4) int
        Face quads (indices into P), consistently oriented.
    sheet : kneeprep.geometry.morph.Surface
        The whole articular sheet (nodes are lifted onto it), mm.
    loop : kneeprep.geometry.rimline.RimLoop
        The rim curve (:func:`sheet_rim_loop`).
    n_even : int
        Arc-length evening sweeps of the rim placement (:func:`kneeprep.geometry.rimline.
        place_on_loop`).
    max_tilt : float
        Sheet faces tilted more than this [deg] from the sheet's mean normal (a rim curling
        over) are left out of the lift (nodes above them go to the closest sheet point).
    fold_tilt : float
        Largest tilt [deg] of a sheet face farther than ``rim_band`` from the rim curve; beyond
        it the sheet is not used as a height field and None is returned.  A face folds over
        in the plane at 90 deg; the margin below 90 is kept apart from ``max_tilt`` so that a
        sheet whose steepest inner face is near ``max_tilt`` (lenhart2015 patellar cartilage:
        79.8 deg, 80.1 deg with 1e-3 mm vertex noise) is not switched to the old sliding by
        noise.
    rim_band : float
        Width [mm] of the band along the rim curve where the sheet may fold.
    rim_cell : float
        Width of the rim cells (across the rim) in the reference layout as a fraction of the
        template's (:func:`_grade_rim_row`); 1 = the template's layout.
    n_metric : int
        Rounds of re-weighting the plane map by the squared plane-to-sheet stretch of each
        edge (so the edges come out even on the sheet, not in the plane); 0 = none.

    Returns
    -------
    P_new : (k, 3) float or None
        New positions on the sheet (None: not done, see ``info["skipped"]``).
    info : dict
        ``tilt_deg``, rim ``placement`` (anchors, spacing), ``n_folded`` (quads folded in the
        plane layout), ``n_outside`` (nodes outside the projected sheet, clamped).
    """
    from kneeprep.geometry.rimline import place_on_loop
    c, B, nrm = plane_frame(sheet.v, sheet.f)
    # a rim that curls over (a cliff edge of the sheet) may fold within ``rim_band`` of the rim
    # curve; farther in, the sheet must be a height field over the plane
    inner = loop.closest(sheet.centroid)[1] > rim_band
    tilt = max_tilt_deg(sheet.v, sheet.f[inner], nrm) if inner.any() else 180.0
    info = dict(tilt_deg=round(tilt, 1))
    if tilt > fold_tilt:
        info["skipped"] = f"the sheet is not a height field over its mean plane (a face " \
                          f"{rim_band} mm or more inside the rim tilted {tilt:.1f} deg > " \
                          f"{fold_tilt:.1f} deg)"
        return None, info
    fn = np.cross(sheet.v[sheet.f[:, 1]] - sheet.v[sheet.f[:, 0]],
                  sheet.v[sheet.f[:, 2]] - sheet.v[sheet.f[:, 0]])
    up = fn @ nrm > np.cos(np.radians(max_tilt)) * np.linalg.norm(fn, axis=1)
    info["n_faces_tilted"] = int((~up).sum())
    lift_surf = sheet.subset(up) if (~up).any() else sheet
    rim_pts, _, pinf = place_on_loop(P[rim_order], loop, n_even)
    info["placement"] = pinf
    # the template's own layout in its plane (mirror images give the same weights)
    c0 = X0.mean(0)
    _, _, vt = np.linalg.svd(X0 - c0, full_matrices=False)
    uv0 = (X0 - c0) @ vt[:2].T
    if rim_cell != 1.0:  # narrower (or wider) rim cells in the reference layout
        uv0 = _grade_rim_row(uv0, edges, rim_order, rim_cell)
    W = mean_value_weights(uv0, edges)
    uv = (P - c) @ B.T
    fixed = np.zeros(len(P), bool); fixed[rim_order] = True
    uv[rim_order] = (rim_pts - c) @ B.T
    uv = harmonic_fill(W, uv, fixed)
    uv_s = (lift_surf.v - c) @ B.T
    free = ~fixed
    for _ in range(n_metric):
        # stretch of each edge from the plane to the sheet (steep parts: > 1); weighting the
        # plane map's edges by its square evens out the edges' lengths on the sheet
        Q = P.copy()
        Q[rim_order] = rim_pts
        Q[free] = lift_to_sheet(uv[free], uv_s, lift_surf.v, lift_surf.f, sheet.closest)[0]
        Wc = W.tocoo()
        l2 = np.linalg.norm(uv[Wc.row] - uv[Wc.col], axis=1)
        l3 = np.linalg.norm(Q[Wc.row] - Q[Wc.col], axis=1)
        st = np.clip(l3 / np.maximum(l2, 1e-12), 1.0, 4.0)
        st = np.where(st > METRIC_MIN_STRETCH, st, 1.0)
        Wm = sp.csr_matrix((Wc.data * st ** 2, (Wc.row, Wc.col)), shape=W.shape)
        rs = np.asarray(Wm.sum(1)).ravel()
        Wm = sp.diags(np.where(rs > 0, 1.0 / np.maximum(rs, 1e-300), 0.0)) @ Wm
        uv = harmonic_fill(Wm, uv, fixed)
    s = quad_orientation(uv, quads)
    sgn = np.sign(np.median(s))
    info["n_folded"] = int((sgn * s <= 0).sum())
    out = P.copy()
    out[rim_order] = rim_pts
    out[free], outside = lift_to_sheet(uv[free], uv_s, lift_surf.v, lift_surf.f, sheet.closest)
    info["n_outside"] = int(outside.sum())
    return out, info


def face_region(sheet, loop, margin: float = 0.0):
    """The sheet's faces inside the rim curve seen along the sheet's mean normal (with the
    faces within ``margin`` mm of the curve): the articular part the interior nodes slide on
    (interior thin spots and bridged bays included).  Returns a Surface."""
    c, B, _ = plane_frame(sheet.v, sheet.f)
    cen = (sheet.centroid - c) @ B.T
    poly = (loop.pts - c) @ B.T
    keep = _inside_polygon(cen, poly)
    if margin > 0:
        keep |= loop.closest(sheet.centroid)[1] <= margin
    return sheet.subset(keep)


# --------------------------------------------------------------------------- column-fit glue
def setup_open_plate(cf, tgt, top_s, tq, pos, opts: dict, bone=None) -> None:
    """Prepare the relaxation for a :class:`kneeprep.geometry.morph._ColumnFit` of a plate on
    an open sheet: the rim curve of the trimmed sheet ``top_s`` (put back on the whole sheet
    ``tgt``) becomes the rim projector, the sheet inside it the articular part; the rim nodes'
    cyclic order is kept for :func:`place_open_plate`.  With ``opts["trim_factor"]`` k > 0 and
    the ``bone`` given, the rim sliver is cut at the thickness k x n_layers x (rim curve length
    / rim nodes) / ``opts["max_aspect_ratio"]`` instead, when that is thinner than
    ``opts["rim_thickness"]`` (the sliver left out costs volume; a thinner rim column needs
    shorter rim cells for the same aspect ratio).  On failure the column fit keeps its
    sliding (``cf.relax_info["skipped"]`` says why)."""
    from kneeprep.geometry.param2d import boundary_loop
    cf.relax_info = dict(options=dict(opts))
    order = pos[boundary_loop(tq, cf.topo.X0)]
    if len(order) != cf.rim_col.sum() or not cf.rim_col[order].all():
        cf.relax_info["skipped"] = "rim columns are not the top face's boundary loop"
        return
    try:
        loop, linfo = sheet_rim_loop(top_s, opts["neck"], opts["sigma"], onto=tgt.closest)
        k = float(opts.get("trim_factor", 0.0))
        if k > 0 and bone is not None and opts.get("rim_thickness", 0.0) > 0:
            # trim the rim sliver only as thick as the aspect-ratio target needs: a rim column
            # of height h over n layers next to rim cells s long has aspect ratio s n / h
            n_layers = cf.cols.shape[1] - 1
            s_rim = loop.length / len(order)
            t_ar = k * n_layers * s_rim / float(opts["max_aspect_ratio"])
            cf.relax_info["trim"] = dict(rim_spacing_mm=round(s_rim, 3),
                                         aspect_thickness_mm=round(t_ar, 3))
            if t_ar < opts["rim_thickness"]:
                from kneeprep.geometry.morph import _largest_piece
                th = bone.closest(tgt.centroid)[1]
                keep = th >= t_ar
                if keep.sum() > 0.5 * len(keep):
                    top_s = _largest_piece(tgt.subset(keep))
                    loop, linfo = sheet_rim_loop(top_s, opts["neck"], opts["sigma"],
                                                 onto=tgt.closest)
                    cf.relax_info["trim"]["rim_thickness_mm"] = round(t_ar, 3)
    except ValueError as e:
        cf.relax_info["skipped"] = f"no rim curve: {e}"
        return
    cf.relax_info["loop"] = linfo
    t_trim = cf.relax_info.get("trim", {}).get("rim_thickness_mm", opts.get("rim_thickness", 0.0))
    if RIM_MIN_THICKNESS_FRAC > 0 and bone is not None and t_trim > 0:
        # a bridged bay (neck cut) can run over thin cartilage: move the curve inward there
        loop, cf.relax_info["loop_thickened"] = thicken_loop(
            loop, tgt, lambda p: bone.closest(p)[1], RIM_MIN_THICKNESS_FRAC * t_trim)
    region = face_region(tgt, loop)
    if len(region.f) < 20:
        cf.relax_info["skipped"] = "no sheet inside the rim curve"
        return
    e = np.concatenate([tq[:, [0, 1]], tq[:, [1, 2]], tq[:, [2, 3]], tq[:, [3, 0]]])
    e = np.unique(np.sort(e, axis=1), axis=0)
    cf.relax = dict(order=order, loop=loop, sheet=tgt, edges=pos[e], quads=pos[tq],
                    n_even=int(opts["n_even"]), max_tilt=float(opts.get("max_tilt", 80.0)),
                    rim_cell=float(opts.get("rim_cell", 1.0)),
                    n_metric=int(opts.get("n_metric", 0)),
                    fold_tilt=float(opts.get("fold_tilt", 85.0)),
                    region=region, rim_old=cf.top_rim, surf_old=cf.top_surf)
    cf.top_rim = loop
    cf.top_surf = region


def place_open_plate(cf, X: np.ndarray) -> np.ndarray | None:
    """Top-face positions (n_columns, 3) of the column fit ``cf`` laid out by
    :func:`relax_face_on_sheet`, or None (then the caller slides as before; the old rim and
    articular part are restored)."""
    r = getattr(cf, "relax", None)
    if r is None:
        return None
    T = cf.cols[:, -1]
    P, info = relax_face_on_sheet(X[T], r["order"], cf.topo.X0[T], r["edges"], r["quads"],
                                  r["region"], r["loop"], r["n_even"], r["max_tilt"],
                                  rim_cell=r["rim_cell"], n_metric=r["n_metric"],
                                  fold_tilt=r["fold_tilt"])
    cf.relax_info.update(info)
    if P is None:
        cf.top_rim, cf.top_surf = r["rim_old"], r["surf_old"]
        cf.relax = None
        return None
    return P


"""Meniscus horns: the last stations laid out again along the horn, end cap on the tip (session 5).

On the lenhart2015 menisci the registration leaves the template's end caps lying along the
*inner side* of the curled horns, short of their tips; the last 6-8 stations fan out from the
inner rim across the horn (inner-rim station spacing 0.5 mm against 2.3 mm at the periphery)
and hold most of the elements below scaled Jacobian 0.5 (docs/meshing.md, "Session 5, meniscus
horn tips (S5-H6)").

:func:`reparam_horn` re-parametrises the last ``n_stations`` stations of one end of the
structured block *inside the mesh itself*.  In the block's parameter plane (u = station index
i0..nc, v = radial index 0..nr) the boundary path B runs along the inner rim (v = 0) to the
end cap, across the cap (u = nc) and back along the periphery (v = nr).  Its 3-D arc length
is measured on the mid-height layer.  The horn tip is the point of B farthest from the kept
station i0 = nc - n_stations; the new end cap is the piece of B of length ``cap_fraction`` x
the width of station i0 centred on the tip; the new inner rim is B from its start to the cap,
the new periphery B from its end back to the cap, each with the stations spread evenly by
arc length.  Interior parameters solve the uniform graph Laplacian with that boundary
(a convex domain with a monotone boundary: one-to-one by Tutte's theorem), and every node
(all height layers) takes the old mesh's bilinear position at its new (u, v) in its layer.
So the nodes stay inside / on the old mesh (on the target where its faces were), and only
their distribution along the horn changes.

Session 6 (S6-H4; on by default through MeshParams.meniscus_horn_*): cap mode "keep" keeps the
old cap and only spaces the stations evenly along the inner rim and the periphery (a horn
whose cap is on its tip already but whose stations are crowded / stretched: lenhart2015
lateral posterior), and "auto" picks "axis" (cap across the tip) for a fanned horn, whose old
inner rim is shorter than ``FAN_RATIO`` x its old periphery, else "keep"; both horns can be
re-placed (docs/meshing.md, "Session 6, meniscus horns (S6-H4)").
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla


#: cap_retarget: the moved cap's top / bottom edge nodes slide on the target's superior /
#: inferior part (True) or on the cap's own top / bottom line (False)
CAP_EDGES_ON_TARGET = False

#: reparam_horn cap_mode "auto": a horn whose old inner rim is shorter than this fraction of
#: its old periphery (over the re-placed stations) is fanned and gets its cap moved to the tip
#: (lenhart2015 medial posterior / anterior 0.27 / 0.3, lateral posterior ~1; S6-H4)
FAN_RATIO = 0.5

#: reparam_horn cap_mode "auto": the layout of a fanned horn ("axis": S6-H4's cut across the
#: horn axis; "path": the chord cap centred on the tip along the boundary path; S7-H1)
FANNED_MODE = "axis"

#: reparam_horn upright, cap_mode "keep": the top / bottom face nodes, shifted along the horn,
#: are moved back onto the old top / bottom face along the superior axis (S6-H4).  Off:
#: lenhart2015 lateral exact p1 0.462 -> 0.502 (met), max 0.95 -> 0.83 mm, but under 1e-3 mm
#: noise 3 / 3 / 3 -> 3 / 4 / 3 unmet (6 meniscus meshes: exact 8 -> 7, noisy 38 -> 39); with
#: the cut caps too the lenhart2015 medial mesh lost its p1 and AR again
UPRIGHT_ON_FACES = False


#: reparam_horn upright, cap_mode "keep": fraction of the lean taken out of the columns
#: (1 = set upright, the default; S6-H7).  lenhart2015 lateral, exact: 0.3-0.75 keep p1 and
#: lower the max 0.84 -> 0.58-0.71 mm (still unmet), 0.1 / 0.25 lose p1 and AR; under 1e-3 mm
#: noise 0.4 / 0.5: 2 / 2 / 3 and 2 / 3 / 2 unmet against 2 / 3 / 2: no target gained, so off.
#: 0.5 since S7-H1, together with HORN_GRADE_KEEP 0.7 and morph.MENISCUS_HORN_EXTEND 0.3
#: (lenhart2015 lateral max 0.84 -> 0.52 mm; 6 noisy seeds 14 -> 10 unmet; docs/meshing.md);
#: MENISCUS_HORN_EXTEND is 0.5 since S9-H1 (the noise-stable registration)
UPRIGHT_KEEP_SCALE = 0.5

#: reparam_horns: the re-placed stations' gaps along the inner rim and the periphery shrink
#: geometrically toward the cap, the last gap this fraction of the first (1 = even), for a
#: "keep" end / a cut ("axis" / "path") end (reparam_horn ``grade``; S7-H1)
HORN_GRADE_KEEP = 0.7
HORN_GRADE_CUT = 1.0
#: reparam_horns, cut ends: the last station gap along each line as this multiple of the new
#: cap's radial spacing (reparam_horn ``last_gap``; overrides HORN_GRADE_CUT; 0 = unused)
HORN_LAST_GAP_CUT = 0.0
#: reparam_horn ``last_gap``: the grade is not taken below this (the first gaps grow)
HORN_GRADE_MIN = 0.3
#: reparam_horns, cut ends: the cut cap bulges toward the tip, its parameter line (1 - b) x
#: the chord + b x the boundary path between the corners (reparam_horn ``bulge``; 0 = the
#: chord, S6-H4; S7-H1)
HORN_CAP_BULGE = 0.2


def _onto_layer_along(Xl: np.ndarray, P: np.ndarray, d) -> np.ndarray:
    """Points P moved along the direction d onto the quad surface of a layer grid.

    Parameters
    ----------
    Xl : ndarray, shape (nr + 1, nc + 1, 3)
        Layer nodes (each quad split into two triangles).
    P : ndarray, shape (..., 3)
    d : array_like, shape (3,)
        Unit direction.

    Returns
    -------
    ndarray, shape (..., 3)
        For each point the intersection of the line P + t d with the surface nearest to P
        (smallest |t|); points whose line misses it stay where they are.
    """
    import trimesh
    nr, nc = Xl.shape[0] - 1, Xl.shape[1] - 1
    idx = np.arange((nr + 1) * (nc + 1)).reshape(nr + 1, nc + 1)
    a, b, c, e = idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]
    tri = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3),
                          np.stack([a, c, e], -1).reshape(-1, 3)])
    m = trimesh.Trimesh(Xl.reshape(-1, 3), tri, process=False)
    Q = np.asarray(P, float).reshape(-1, 3)
    d = np.asarray(d, float) / np.linalg.norm(d)
    out = Q.copy()
    best = np.full(len(Q), np.inf)
    for sign in (1.0, -1.0):
        loc, ri, _ = m.ray.intersects_location(Q, np.tile(sign * d, (len(Q), 1)),
                                              multiple_hits=True)
        if len(ri):
            t = np.abs((loc - Q[ri]) @ d)
            for r, tt, pt in zip(ri, t, loc):
                if tt < best[r]:
                    best[r] = tt; out[r] = pt
    return out.reshape(np.shape(P))


def _param_boundary(nc: int, nr: int, i0: int):
    """Integer (u, v) vertices of the boundary path B: inner rim -> cap -> periphery."""
    inner = [(u, 0) for u in range(i0, nc + 1)]
    cap = [(nc, v) for v in range(1, nr + 1)]
    outer = [(u, nr) for u in range(nc - 1, i0 - 1, -1)]
    return np.array(inner + cap + outer, float)


def _interp_path(s_nodes, uv, s):
    """(u, v) at arc lengths s along a path with vertices uv at arc lengths s_nodes."""
    return np.stack([np.interp(s, s_nodes, uv[:, 0]), np.interp(s, s_nodes, uv[:, 1])], -1)


def tutte_grid(boundary_uv: dict, n_u: int, n_v: int) -> np.ndarray:
    """Interior of a structured 2-D grid by the uniform graph Laplacian.

    Parameters
    ----------
    boundary_uv : dict
        "u0", "u1" : (n_v + 1, 2) the grid lines a = 0 and a = n_u; "v0", "v1" : (n_u + 1, 2)
        the lines b = 0 and b = n_v (corners must agree).
    n_u, n_v : int
        Cells in a and b.

    Returns
    -------
    ndarray, shape (n_u + 1, n_v + 1, 2)
        Grid points; interior points are the average of their 4 neighbours.
    """
    P = np.zeros((n_u + 1, n_v + 1, 2))
    P[0] = boundary_uv["u0"]; P[-1] = boundary_uv["u1"]
    P[:, 0] = boundary_uv["v0"]; P[:, -1] = boundary_uv["v1"]
    if n_u < 2 or n_v < 2:
        return P
    ni, nj = n_u - 1, n_v - 1
    idx = np.arange(ni * nj).reshape(ni, nj)
    rows, cols, vals = [], [], []
    rhs = np.zeros((ni * nj, 2))
    for a in range(1, n_u):
        for b in range(1, n_v):
            r = idx[a - 1, b - 1]
            rows.append(r); cols.append(r); vals.append(4.0)
            for da, db in ((1, 0), (-1, 0), (0, 1), (0, -1)):
                aa, bb = a + da, b + db
                if 1 <= aa < n_u and 1 <= bb < n_v:
                    rows.append(r); cols.append(idx[aa - 1, bb - 1]); vals.append(-1.0)
                else:
                    rhs[r] += P[aa, bb]
    A = sp.csc_matrix((vals, (rows, cols)), shape=(ni * nj, ni * nj))
    sol = spla.splu(A).solve(rhs)
    P[1:-1, 1:-1] = sol.reshape(ni, nj, 2)
    return P


def sample_layer(Xl: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear position of parameter points in one height layer of the block.

    Parameters
    ----------
    Xl : ndarray, shape (nr + 1, nc + 1, 3)
        Layer nodes, [v, u] (radial, station).
    uv : ndarray, shape (..., 2)
        Parameters (u station, v radial), within [0, nc] x [0, nr].

    Returns
    -------
    ndarray, shape (..., 3)
    """
    nr, nc = Xl.shape[0] - 1, Xl.shape[1] - 1
    u = np.clip(uv[..., 0], 0, nc); v = np.clip(uv[..., 1], 0, nr)
    iu = np.clip(np.floor(u).astype(int), 0, nc - 1); jv = np.clip(np.floor(v).astype(int), 0, nr - 1)
    a = (u - iu)[..., None]; b = (v - jv)[..., None]
    return ((1 - a) * (1 - b) * Xl[jv, iu] + a * (1 - b) * Xl[jv, iu + 1]
            + a * b * Xl[jv + 1, iu + 1] + (1 - a) * b * Xl[jv + 1, iu])


def station_fractions(n: int, grade: float = 1.0) -> np.ndarray:
    """Fractions 0 = t_0 < ... < t_n = 1 of n gaps shrinking geometrically.

    Parameters
    ----------
    n : int
        Number of gaps (>= 1).
    grade : float
        Last gap / first gap (> 0; 1 = even spacing).

    Returns
    -------
    ndarray, shape (n + 1,)
    """
    if n < 1 or not grade > 0:
        raise ValueError(f"station_fractions: n={n}, grade={grade} (expected n >= 1, grade > 0)")
    if n == 1 or grade == 1.0:
        return np.arange(n + 1) / n
    gaps = grade ** (np.arange(n) / (n - 1))
    return np.concatenate([[0.0], np.cumsum(gaps) / gaps.sum()])


def grade_for_last_gap(n: int, length: float, last: float) -> float:
    """Grade (last gap / first gap) of n geometric gaps over ``length`` whose last gap is
    ``last`` (1 when the even gap length / n is already no longer).

    Parameters
    ----------
    n : int
        Gaps (>= 1).
    length, last : float
        mm (> 0).

    Returns
    -------
    float
        In (0, 1].
    """
    if n < 1 or not length > 0 or not last > 0:
        raise ValueError(f"grade_for_last_gap: n={n}, length={length}, last={last} (expected "
                         f"n >= 1 and positive lengths)")
    if n == 1 or last >= length / n:
        return 1.0

    def last_of(g):  # last gap of the geometric spacing with grade g (increasing in g)
        f = station_fractions(n, g)
        return length * (f[-1] - f[-2])

    lo, hi = 1e-6, 1.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if last_of(mid) < last else (lo, mid)
    return 0.5 * (lo + hi)


def reparam_horn(X: np.ndarray, G: np.ndarray, n_stations: int, cap_fraction: float = 0.5,
                 end: str = "posterior", cut: bool = False, upright: int = 0,
                 cap_mode: str = "path", up=None, grade: float = 1.0,
                 last_gap: float | None = None, bulge: float = 0.0):
    """Lay the last ``n_stations`` stations of one end of a meniscus block out again along
    the horn, with the end cap on the horn's tip.

    Parameters
    ----------
    X : ndarray, shape (n, 3)
        Nodes (mm).
    G : ndarray, int, shape (nh + 1, nr + 1, nc + 1)
        Node grid (:func:`kneeprep.geometry.meniscus_fit.meniscus_grid`); station nc is the
        posterior end cap, station 0 the anterior one.
    n_stations : int
        Stations re-placed (1 <= value < nc); station nc - n_stations is kept.
    cap_fraction : float
        Width of the new end cap (mid-height, along the old boundary) as a fraction of the
        kept station's mid-height width (0 < value <= 2).
    end : {"posterior", "anterior"}
    cut : bool
        False: the new cap follows B across the tip; True: the cap is the straight line (in
        the parameter plane) between its two corners on B, so the tip beyond it is left out.
    up : array_like, shape (3,), optional
        Superior direction for ``upright`` (morph: the aligned template's superior axis);
        default the normal of the block's best-fit plane, pointing from bottom to top layer.
    cap_mode : {"path", "axis"}
        "path": the cap corners are ``cap_fraction`` x width apart along B, centred on the
        tip; "axis": B is cut across the horn axis (kept station's centroid -> tip) at the
        depth ``cap_fraction`` x width / 2 from the tip (corners where B first and last
        reaches that depth), so the cap runs across the horn.  "auto": "axis" where the
        horn is fanned (the old inner rim shorter than ``FAN_RATIO`` x the old periphery over
        the re-placed stations: the cap lies along the horn's inner side), else "keep".
        "keep": the old cap (no tip
        left out, ``cap_fraction`` unused): the stations are only re-spaced evenly along the
        inner rim and the periphery up to it.
    upright : int
        0: every layer takes the same (u, v).  n > 0: the columns are set upright along the
        horn: in each layer but the mid-height one the node moves along the horn (the mid
        layer's tangent normal to ``up``) by w x its offset from the mid-layer node, w
        ramping 0 -> 1 over the first n re-placed stations (the registration leaves the stations leaning along
        the arc: lenhart2015 medial cap columns 1.3-2.0 mm over 1.3-1.7 mm height).
    grade : float
        Station gaps along the new inner rim and periphery: geometric, the last (at the cap)
        ``grade`` x the first (0 < value <= 1; 1 = evenly spaced by arc length).
    last_gap : float, optional
        Instead of ``grade``: the last gap of each of the two lines is at most ``last_gap`` x
        the new cap's radial spacing (its width along B / nr), geometric grading
        (:func:`grade_for_last_gap`, grade not below ``HORN_GRADE_MIN``), even where that is
        not shorter.
    bulge : float
        ``cut``: the cap's parameter line is (1 - bulge) x the chord + bulge x the path B
        between the corners (0 = the chord; 0 <= value < 1), so the cap's middle reaches
        toward the tip.

    Returns
    -------
    X : ndarray, shape (n, 3)
        Moved nodes (the stations beyond the kept one; others unchanged).
    info : dict
        ``tip_s`` / ``path_mm`` (arc length of the tip on B and B's length, mm),
        ``cap_mm`` (new cap width along B), ``inner_mm`` / ``outer_mm`` (new inner-rim and
        periphery lengths), ``uv`` ((n_stations + 1, nr + 1, 2) new parameters).
    """
    nh, nr, nc = G.shape[0] - 1, G.shape[1] - 1, G.shape[2] - 1
    if not 1 <= n_stations < nc:
        raise ValueError(f"reparam_horn: n_stations={n_stations} (expected 1 <= value < {nc})")
    if not 0 < cap_fraction <= 2:
        raise ValueError(f"reparam_horn: cap_fraction={cap_fraction} (expected 0 < value <= 2)")
    if cap_mode not in ("path", "axis", "keep", "auto"):
        raise ValueError(f"reparam_horn: cap_mode={cap_mode!r} (expected 'path', 'axis', "
                         f"'keep' or 'auto')")
    if end not in ("posterior", "anterior"):
        raise ValueError(f"reparam_horn: end={end!r} (expected 'posterior' or 'anterior')")
    if not 0 <= bulge < 1:
        raise ValueError(f"reparam_horn: bulge={bulge} (expected 0 <= value < 1)")
    if not 0 < grade <= 1:
        raise ValueError(f"reparam_horn: grade={grade} (expected 0 < value <= 1)")
    Gs = G if end == "posterior" else G[:, :, ::-1]
    X = np.array(X, float)
    i0 = nc - n_stations
    km = nh // 2
    B = _param_boundary(nc, nr, i0)
    Pm = X[Gs[km, B[:, 1].astype(int), B[:, 0].astype(int)]]
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(Pm, axis=0), axis=1))])
    S = s[-1]
    c0 = X[Gs[:, :, i0].ravel()].mean(0)
    # tip: farthest point of B from the kept station (linear in between vertices: check the
    # vertices, then refine on the two neighbouring segments)
    kt = int(np.argmax(np.linalg.norm(Pm - c0, axis=1)))
    s_tip = s[kt]
    width = float(np.linalg.norm(X[Gs[km, nr, i0]] - X[Gs[km, 0, i0]]))
    lo, hi = 0.1 * S, 0.9 * S  # the new inner rim / periphery keep some length
    fan = float(s[n_stations] / max(S - s[n_stations + nr], 1e-12))  # inner / outer length
    if cap_mode == "auto":  # a fanned horn (cap along its inner side): cut across the tip;
        # else the cap is on the tip already and only the spacing is re-done
        cap_mode = FANNED_MODE if fan < FAN_RATIO else "keep"
    cap_depth = None
    if cap_mode == "axis":
        # cut across the horn axis (kept station's centroid -> tip) at depth
        # cap_fraction x width / 2 from the tip: cap corners where B first / last reaches it
        ax = Pm[kt] - c0; ax /= max(np.linalg.norm(ax), 1e-12)
        ss = np.linspace(0, S, 4001)
        tt = (np.stack([np.interp(ss, s, Pm[:, c]) for c in range(3)], -1) - c0) @ ax

        def corners(depth):
            reach = np.flatnonzero(tt >= tt.max() - depth)
            a, b = float(ss[reach[0]]), float(ss[reach[-1]])
            a = min(max(a, lo), hi - 1e-6)
            return a, max(min(b, hi), a + 1e-6)
        cap_depth = 0.5 * cap_fraction * width
        s_a, s_b = corners(cap_depth)
    elif cap_mode == "keep":  # the old cap: only the stations before it are re-spaced
        s_a, s_b = float(s[n_stations]), float(s[n_stations + nr])
    else:
        w = min(cap_fraction * width, 0.8 * S)
        s_a = s_tip - 0.5 * w; s_b = s_tip + 0.5 * w
        if s_a < lo:
            s_b += lo - s_a; s_a = lo
        if s_b > hi:
            s_a -= s_b - hi; s_b = hi
        s_a = max(s_a, lo)
    if last_gap is not None:  # grade each line so its last gap matches the cap's spacing
        lg = last_gap * (s_b - s_a) / nr
        t_in = station_fractions(n_stations, max(HORN_GRADE_MIN,
                                                 grade_for_last_gap(n_stations, s_a, lg)))
        t_out = station_fractions(n_stations, max(HORN_GRADE_MIN,
                                                  grade_for_last_gap(n_stations, S - s_b, lg)))
    else:
        t_in = t_out = station_fractions(n_stations, grade)
    inner = _interp_path(s, B, s_a * t_in)
    outer = _interp_path(s, B, S - (S - s_b) * t_out)
    if cut:  # the cap on the straight chord (in parameters) between its corners: the tip
        # piece of B between them is left out of the mesh
        ca, cb = _interp_path(s, B, np.array([s_a, s_b]))
        cap = ca + (cb - ca) * (np.arange(nr + 1) / nr)[:, None]
        if bulge:  # the middle toward the tip: part of the way to B
            cap = (1 - bulge) * cap + bulge * _interp_path(
                s, B, s_a + (s_b - s_a) * np.arange(nr + 1) / nr)
    else:
        cap = _interp_path(s, B, s_a + (s_b - s_a) * np.arange(nr + 1) / nr)
    kept = np.stack([np.full(nr + 1, float(i0)), np.arange(nr + 1, dtype=float)], -1)
    uv = tutte_grid(dict(u0=kept, u1=cap, v0=inner, v1=outer), n_stations, nr)
    layers = [X[Gs[k]] for k in range(nh + 1)]  # (nr + 1, nc + 1, 3) each
    mid = sample_layer(layers[km], uv)
    if upright:
        if up is None:  # normal of the block's best-fit plane (a meniscus is flat), upward
            Q = X[G.ravel()] - X[G.ravel()].mean(0)
            up = np.linalg.svd(Q, full_matrices=False)[2][-1]
            if ((X[Gs[nh]] - X[Gs[0]]).reshape(-1, 3) @ up).sum() < 0:
                up = -up
        up = np.asarray(up, float) / np.linalg.norm(up)
        du = np.zeros_like(uv); du[..., 0] = 1e-3
        tan = sample_layer(layers[km], np.clip(uv + du, 0, [nc, nr])) - sample_layer(
            layers[km], np.clip(uv - du, 0, [nc, nr]))
        tan -= (tan @ up)[..., None] * up
        tan /= np.maximum(np.linalg.norm(tan, axis=-1, keepdims=True), 1e-12)
        w = np.clip(np.arange(n_stations + 1) / upright, 0, 1)
        if cap_mode == "keep":  # the columns only partly upright
            w = w * UPRIGHT_KEEP_SCALE
        w = w[:, None]
    for k in range(nh + 1):
        new = sample_layer(layers[k], uv)  # (n_stations + 1, nr + 1, 3)
        if upright and k != km:
            # the column leans along the horn: this layer's node moves along the horn (the
            # mid layer's horizontal tangent) by w x its offset from the mid-layer node; the
            # later projections put it back onto the target
            new = new - w[..., None] * (((new - mid) * tan).sum(-1))[..., None] * tan
            if UPRIGHT_ON_FACES and cap_mode == "keep" and k in (0, nh):  # top / bottom
                # face: back onto the old face along `up` (the shift along the horn left it
                # off a sloping face; with a cut cap measured worse, so "keep" only)
                new = _onto_layer_along(layers[k], new, up)
        X[Gs[k, :, i0:].T] = new
    info = dict(end=end, tip_s=float(s_tip), path_mm=float(S), cap_mm=float(s_b - s_a),
                cap_depth_mm=cap_depth, cap_mode=cap_mode, fan_ratio=fan,
                inner_mm=float(s_a), outer_mm=float(S - s_b), uv=uv)
    return X, info


def reparam_horns(X: np.ndarray, template, n_stations=(0, 0), cap_fraction: float = 0.4,
                  min_gain: float | None = 0.5, cut: bool = True, upright: int = 0,
                  cap_mode: str = "path", min_poor: float = 0.0, up=None,
                  retry_flat: bool = False, keep_stations=None):
    """:func:`reparam_horn` at both ends of a meniscus mesh, each end kept only if it helps.

    Parameters
    ----------
    X : ndarray, shape (n, 3)
        Nodes (mm) of the projected mesh.
    template : HexTemplate
        The meniscus template (structured block, :func:`meniscus_grid`).
    n_stations : (int, int)
        Stations re-placed at the (anterior, posterior) end; 0 = that end untouched.
    cap_fraction : float or (float, float)
        See :func:`reparam_horn`; a pair gives the (anterior, posterior) values.
    cut, upright, cap_mode, up : see :func:`reparam_horn`.
    min_gain : float or None
        An end is kept only if none of its re-placed stations' elements is inverted and the
        number of them below scaled Jacobian 0.5 falls to at most (1 - ``min_gain``) x its
        number before; None = kept unless inverted.
    keep_stations : (int, int), optional
        ``cap_mode`` "auto": stations re-spaced at the (anterior, posterior) end where the
        horn is not fanned ("keep"; None = ``n_stations``).  The fan is judged over the
        ``n_stations`` of the end.
    retry_flat : bool
        An end whose upright columns invert an element is laid out once more with
        ``upright`` 0 (S6-H4; False: that end is left as it was).
    min_poor : float
        An end is only tried if at least this fraction of its stations' elements are below
        scaled Jacobian 0.5 (a fanned horn; 0 = always).

    Returns
    -------
    X : ndarray, shape (n, 3)
    info : dict
        ``ends_moved`` (list of "anterior" / "posterior"), per end ``sj_before`` /
        ``sj_after`` (minimum scaled Jacobian of its stations' elements),
        ``below_0_5_before`` / ``below_0_5_after``, ``kept`` and the :func:`reparam_horn`
        figures (without ``uv``).
    """
    from kneeprep.geometry.meniscus_fit import meniscus_grid
    from kneeprep.geometry.meniscus_rim import station_of_elements
    from kneeprep.geometry.morph import _scaled_jacobian
    if min_gain is not None and not 0 <= min_gain <= 1:
        raise ValueError(f"reparam_horns: min_gain={min_gain} (expected 0..1 or None)")
    if not 0 <= min_poor <= 1:
        raise ValueError(f"reparam_horns: min_poor={min_poor} (expected 0..1)")
    G = meniscus_grid(template)
    nc = G.shape[2] - 1
    el = template.elements
    st = station_of_elements(G, len(el))
    info = dict(ends_moved=[])
    for e, (end, n) in enumerate(zip(("anterior", "posterior"), n_stations)):
        if not n:
            continue
        mode = cap_mode
        if cap_mode == "auto":  # fanned (cut the cap across the tip) or not (keep the cap)?
            mode = reparam_horn(X, G, int(n), cap_fraction[e] if np.ndim(cap_fraction)
                                else cap_fraction, end, cut, 0, "auto", up)[1][
                "cap_mode"]
            if mode == "keep" and keep_stations is not None and keep_stations[e]:
                n = min(int(keep_stations[e]), nc - 1)
        blk = st >= nc - n if end == "posterior" else st < n
        s0 = _scaled_jacobian(X, el[blk])
        cf = cap_fraction[e] if np.ndim(cap_fraction) else cap_fraction
        for upr in ((upright, 0) if upright and retry_flat else (upright,)):
            # the upright columns can invert an element at the cap corner (lenhart2015
            # lateral): then once more without
            cut_end = mode in ("axis", "path")
            Y, inf = reparam_horn(X, G, int(n), cf, end, cut, upr, mode, up,
                                  grade=HORN_GRADE_CUT if cut_end else HORN_GRADE_KEEP,
                                  last_gap=HORN_LAST_GAP_CUT if cut_end and HORN_LAST_GAP_CUT
                                  else None,
                                  bulge=HORN_CAP_BULGE if cut and cut_end else 0.0)
            s1 = _scaled_jacobian(Y, el[blk])
            if s1.min() > 0:
                break
        inf.pop("uv"); inf["upright"] = int(upr)
        b0, b1 = int((s0 < 0.5).sum()), int((s1 < 0.5).sum())
        inf.update(sj_before=float(s0.min()), sj_after=float(s1.min()),
                   below_0_5_before=b0, below_0_5_after=b1)
        ok = (s1.min() > 0 and b0 >= min_poor * len(s0)
              and (min_gain is None or (b0 > 0 and b1 <= (1 - min_gain) * b0)))
        inf["kept"] = bool(ok)
        if ok:
            X = Y; info["ends_moved"].append(end)
        info[end] = inf
    return X, info


def cap_retarget(X: np.ndarray, G: np.ndarray, proj, ends):
    """Let the end-cap nodes of the moved ends slide on the mesh's own cap (a cut face
    inside the target) instead of the target's end-cap part.

    Parameters
    ----------
    X : ndarray, shape (n, 3)
        Nodes after :func:`reparam_horns`.
    G : ndarray, int, shape (nh + 1, nr + 1, nc + 1)
    proj : kneeprep.geometry.morph._Projector
        Groups keyed by "+"-joined part names ("posterior_horn_end", ...).
    ends : list of str
        "anterior" / "posterior".

    Returns
    -------
    _Projector
        Shallow copy; groups with the ends' "<end>_horn_end" part slide on the cap face (face
        nodes) or on the cap's border line shared with their other part (edge / corner nodes;
        the top / bottom edges on the target's superior / inferior part when
        ``CAP_EDGES_ON_TARGET`` and the projector has them).
    """
    import copy
    from kneeprep.geometry.meniscus_rim import _grid_surface, _polyline
    nh, nr, nc = G.shape[0] - 1, G.shape[1] - 1, G.shape[2] - 1
    pr = copy.copy(proj); pr.groups = dict(proj.groups)
    for end in ends:
        gi = G[:, :, nc] if end == "posterior" else G[:, :, 0]  # (nh + 1, nr + 1)
        face = _grid_surface(X, gi)
        lines = dict(superior=_polyline(X[gi[nh]]), inferior=_polyline(X[gi[0]]),
                     inner_rim=_polyline(X[gi[:, 0]]), periphery=_polyline(X[gi[:, nr]]))
        part = f"{end}_horn_end"
        for key, (idx, fn) in proj.groups.items():
            ks = key.split("+")
            if part not in ks:
                continue
            other = [k for k in ks if k in lines]
            fn = lines[other[0]].closest if other else face.closest
            if CAP_EDGES_ON_TARGET and other and other[0] in ("superior", "inferior"):
                # the cap's top / bottom edge stays on the target's superior / inferior part
                parts = getattr(getattr(proj, "topo", None), "parts", None)
                ps = getattr(proj, "part_surf", {})
                if parts is not None and parts.index(other[0]) in ps:
                    fn = ps[parts.index(other[0])].closest
            pr.groups[key] = (idx, fn)
    return pr


def extend_to_tip(X: np.ndarray, G: np.ndarray, end: str, target, n_ramp: int = 8,
                  fraction: float = 1.0, max_mm: float = 3.0, along: str = "axis",
                  per_layer: bool = False):
    """Carry a horn's last stations out along the horn to the target's tip.

    The horn direction ``a`` is the mid-layer centroid of station nc - 3 -> the cap's (station
    nc at the posterior end, 0 at the anterior one); the reach is the median, over the cap's
    inner nodes (height layers 1..nh - 1, radial 1..nr - 1) that lie inside the target, of
    the distance along ``a`` to where the ray leaves the target.  Station nc - n_ramp + m
    moves by ``fraction`` x reach x m / n_ramp along ``a`` (m = 0..n_ramp): the kept stations
    stay, the cap moves the whole reach, the stations in between are stretched evenly.

    Parameters
    ----------
    X : ndarray, shape (n, 3)
        Nodes (mm).
    G : ndarray, int, shape (nh + 1, nr + 1, nc + 1)
        Node grid (:func:`kneeprep.geometry.meniscus_fit.meniscus_grid`).
    end : {"posterior", "anterior"}
    target : object with ``v`` (m, 3) and ``f`` (k, 3)
        The closed target surface (mm).
    n_ramp : int
        Stations over which the move ramps up (1 <= value < nc).
    fraction : float
        Part of the reach moved (0 < value <= 1).
    max_mm : float
        Largest move (mm).
    along : {"axis", "tangent"}
        "axis": every station moves along ``a``; "tangent": station i along the unit tangent
        of the mid-layer station centroids there (central differences; one-sided at the cap).
    per_layer : bool
        Each height layer k moves by its own reach: the median over its cap nodes (radial
        1..nr - 1) of the ray distance, 0 for a node outside the target (so a layer whose
        cap edge already sticks out stays).

    Returns
    -------
    X : ndarray, shape (n, 3)
    info : dict
        ``reach_mm`` (median reach, mm), ``moved_mm`` (the cap's move), ``n_inside`` (cap
        nodes used).
    """
    import trimesh
    nh, nr, nc = G.shape[0] - 1, G.shape[1] - 1, G.shape[2] - 1
    if end not in ("posterior", "anterior"):
        raise ValueError(f"extend_to_tip: end={end!r} (expected 'posterior' or 'anterior')")
    if not 1 <= n_ramp < nc or not 0 < fraction <= 1:
        raise ValueError(f"extend_to_tip: n_ramp={n_ramp}, fraction={fraction} (expected "
                         f"1 <= n_ramp < {nc}, 0 < fraction <= 1)")
    Gs = G if end == "posterior" else G[:, :, ::-1]
    X = np.array(X, float)
    km = nh // 2
    c_cap = X[Gs[km, :, nc]].mean(0); c_in = X[Gs[km, :, nc - 3]].mean(0)
    a = c_cap - c_in; a /= max(np.linalg.norm(a), 1e-12)
    m = trimesh.Trimesh(np.asarray(target.v, float), np.asarray(target.f), process=False)
    P = X[Gs[1:nh, 1:nr, nc].ravel()]
    inside = m.contains(P)
    reach = []
    if inside.any():
        Q = P[inside]
        loc, ri, _ = m.ray.intersects_location(Q, np.tile(a, (len(Q), 1)), multiple_hits=False)
        for r, l in zip(ri, loc):
            tt = float((l - Q[r]) @ a)
            if tt > 0:
                reach.append(tt)
    med = float(np.median(reach)) if reach else 0.0
    d = min(fraction * med, max_mm)
    dk = np.full(nh + 1, d)
    if per_layer:  # every layer by its own reach (outside nodes: 0)
        R = X[Gs[:, 1:nr, nc]].reshape(-1, 3)
        ins = m.contains(R)
        rr = np.zeros(len(R))
        if ins.any():
            Q = R[ins]
            loc, ri, _ = m.ray.intersects_location(Q, np.tile(a, (len(Q), 1)),
                                                   multiple_hits=False)
            w = np.zeros(len(Q))
            for r, l in zip(ri, loc):
                w[r] = max(float((l - Q[r]) @ a), 0.0)
            rr[ins] = w
        dk = np.minimum(fraction * np.median(rr.reshape(nh + 1, nr - 1), axis=1), max_mm)
    if dk.max() > 0:
        C = X[Gs[km]].mean(0)  # (nc + 1, 3) mid-layer station centroids
        Tn = np.gradient(C, axis=0)
        Tn /= np.maximum(np.linalg.norm(Tn, axis=1, keepdims=True), 1e-12)
        for mm in range(1, n_ramp + 1):
            i = nc - n_ramp + mm
            for k in range(nh + 1):
                X[Gs[k, :, i]] += (dk[k] * mm / n_ramp) * (a if along == "axis" else Tn[i])
    return X, dict(end=end, reach_mm=med, moved_mm=d, n_inside=int(inside.sum()),
                   moved_layers_mm=[float(x) for x in dk])

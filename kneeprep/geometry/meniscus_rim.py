"""Inner rim of a meniscus mesh placed where the target is ``h_cut`` thick (session 5).

The segmented meniscus ends at its inner edge in a thin wedge tip (lenhart2015 medial: 0.45 mm
thick 0.35 mm from the tip).  With the "project" fit the template's inner-rim column follows
the tip down to a few tenths of a mm, so its vertical edges (1/4 of that height) are 0.08-0.11
mm long against 1.2-1.5 mm circumferential edges: aspect ratios 12-17 (docs/meshing.md).

:func:`cut_inner_rim` moves the inner rim inward onto a *wall* inside the target instead:

1. thickness of the target at its vertices (:func:`vertex_thickness`): a superior vertex's
   distance to the inferior part, an inferior vertex's to the superior part (mm);
2. the iso-lines ``thickness = h_cut`` on the superior and on the inferior part
   (:func:`iso_line`: linear interpolation in each triangle, chained, the longest piece);
3. the wall between them (:func:`wall_surface`): rungs from the superior line to the closest
   points of the inferior one, each rung a quadratic Bezier bulging ``bulge`` x toward the tip
   (0 = a ruled, flat wall; the curve stays inside the triangle rung-tip, so inside a wedge);
4. the projector's groups: inner-rim face nodes onto the wall, the superior / inferior edge
   nodes of the inner rim onto the two lines, superior / inferior face nodes onto their parts
   without the faces thinner than ``h_cut`` near the tip.

Distances and volumes are still measured against the whole target (the wedge tip beyond the
wall is left out of the mesh and counts as volume error).
"""
from __future__ import annotations

import numpy as np

from kneeprep.errors import MeshError


def vertex_thickness(v: np.ndarray, f: np.ndarray, face_lab: np.ndarray, i_sup: int,
                     i_inf: int, return_parts: bool = False):
    """Thickness of a meniscus target at its vertices.

    Parameters
    ----------
    v : ndarray, shape (nv, 3)
        Target vertices (mm).
    f : ndarray, shape (nf, 3)
        Target triangles.
    face_lab : ndarray, shape (nf,)
        Part index of every face.
    i_sup, i_inf : int
        Part indices of the superior and inferior faces.

    Returns
    -------
    ndarray, shape (nv,)
        mm: distance to the superior part plus distance to the inferior part (exact closest
        points).  A superior vertex gets its distance to the inferior part (the local
        thickness), an inferior one its distance to the superior part, a vertex of a wall
        between them (inner rim, periphery) the wall's height, the wedge tip ~0.
    d_sup, d_inf : ndarray, shape (nv,)
        Only if ``return_parts``: the two distances (mm).
    """
    from kneeprep.geometry.morph import Surface
    sup = face_lab == i_sup; inf = face_lab == i_inf
    if sup.sum() < 4 or inf.sum() < 4:
        raise MeshError("meniscus inner rim: the target has no superior or inferior part")
    S = Surface(v, f)
    d_sup = S.subset(sup).closest(v, exact=True)[1]
    d_inf = S.subset(inf).closest(v, exact=True)[1]
    if return_parts:
        return d_sup + d_inf, d_sup, d_inf
    return d_sup + d_inf


def iso_line(v: np.ndarray, f: np.ndarray, val: np.ndarray, level: float) -> list:
    """Polylines where a piecewise-linear vertex field crosses ``level``.

    Parameters
    ----------
    v : ndarray, shape (nv, 3)
    f : ndarray, shape (nf, 3)
        Triangles searched (a subset of a surface's faces).
    val : ndarray, shape (nv,)
        Field at the vertices (finite on the vertices of ``f``).
    level : float

    Returns
    -------
    list of ndarray, shape (k, 3)
        The chained pieces of the iso-line (k >= 2 points each; a closed piece repeats no
        point), longest first; empty if the level is not crossed.
    """
    from kneeprep.geometry.meniscus_fit import _chain_loops
    d = val[f] - level
    segs = []
    for tri, dd in zip(f, d):
        pts = []
        for a, b in ((0, 1), (1, 2), (2, 0)):
            if (dd[a] < 0) != (dd[b] < 0):
                w = dd[a] / (dd[a] - dd[b])
                pts.append(v[tri[a]] + w * (v[tri[b]] - v[tri[a]]))
        if len(pts) == 2:
            segs.append(pts)
    if not segs:
        return []
    loops = [P for P in _chain_loops(np.asarray(segs), tol=1e-9) if len(P) >= 2]
    lens = [_length(P) for P in loops]
    return [loops[k] for k in np.argsort(lens)[::-1]]


def _length(P: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(P, axis=0), axis=1).sum())


def _resample(P: np.ndarray, step: float) -> np.ndarray:
    """Polyline P (k, 3) resampled evenly with spacing about ``step`` (ends kept)."""
    d = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(P, axis=0), axis=1))]
    n = max(2, int(np.ceil(d[-1] / step)) + 1)
    s = np.linspace(0, d[-1], n)
    return np.column_stack([np.interp(s, d, P[:, c]) for c in range(3)])


def wall_surface(tops, bottoms, tip_fn=None, bulge: float = 0.0, step: float = 0.25,
                 n_profile: int = 4, max_rung: float = np.inf):
    """Triangulated wall between superior and inferior polylines.

    Parameters
    ----------
    tops : list of ndarray, shape (k, 3)
        Superior iso-line pieces (mm).
    bottoms : list of ndarray, shape (m, 3)
        Inferior iso-line pieces (mm).
    tip_fn : callable or None
        points (r, 3) -> (closest points (r, 3), ...) on the wedge tip (e.g. the target's
        inner-rim part); needed when ``bulge`` > 0.
    bulge : float
        Rung profile: quadratic Bezier from the top point to the bottom point with its control
        point at the rung's midpoint moved 2 x ``bulge`` x toward the tip point (the part of
        (tip - midpoint) normal to the rung), so the rung's midpoint moves ``bulge`` x that
        way; 0 = straight rungs.  For 0 <= bulge <= 1/2 the curve lies in the triangle (top,
        bottom, tip).
    step : float
        Spacing of the rungs along each top piece (mm).
    n_profile : int
        Segments per rung.
    max_rung : float
        Rungs longer than this (mm) are left out (a top point with no bottom line under it).

    Returns
    -------
    vertices : ndarray, shape (nv, 3)
    faces : ndarray, shape (nf, 3)
        Strips of quads (two triangles each) between consecutive rungs; (0, 3) if none.
    """
    from kneeprep.geometry.morph import Polyline
    if not tops or not bottoms:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    Ba = np.concatenate([B[:-1] for B in bottoms]); Bb = np.concatenate([B[1:] for B in bottoms])
    pl = Polyline(Ba, Bb)
    verts, faces = [], []
    nv = 0
    s = np.linspace(0, 1, n_profile + 1)[None, :, None]
    for top in tops:
        T = _resample(np.asarray(top, float), step)
        Bq = pl.closest(T)[0]
        ok = np.linalg.norm(Bq - T, axis=1) <= max_rung
        M = 0.5 * (T + Bq)
        C = M.copy()
        if bulge > 0:
            if tip_fn is None:
                raise ValueError("wall_surface: bulge > 0 needs tip_fn")
            q = tip_fn(M)[0]
            r = Bq - T
            r /= np.maximum(np.linalg.norm(r, axis=1, keepdims=True), 1e-12)
            dq = q - M
            dq -= (dq * r).sum(1, keepdims=True) * r
            C = M + 2.0 * bulge * dq
        W = ((1 - s) ** 2 * T[:, None] + 2 * s * (1 - s) * C[:, None] + s ** 2 * Bq[:, None])
        n_p = W.shape[1]
        idx = nv + np.arange(W.shape[0] * n_p).reshape(-1, n_p)
        pair = np.flatnonzero(ok[:-1] & ok[1:])
        a = idx[pair][:, :-1].ravel(); b = idx[pair + 1][:, :-1].ravel()
        c = idx[pair + 1][:, 1:].ravel(); d = idx[pair][:, 1:].ravel()
        faces += [np.stack([a, b, c], 1), np.stack([a, c, d], 1)]
        verts.append(W.reshape(-1, 3)); nv += W.shape[0] * n_p
    F = np.concatenate(faces)
    if len(F) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    V = np.concatenate(verts)
    used, inv = np.unique(F, return_inverse=True)
    return V[used], inv.reshape(-1, 3)


def cut_inner_rim(proj, tgt, face_lab: np.ndarray, parts, h_cut: float = 0.6,
                  bulge: float = 0.0, min_piece: float = 1.0):
    """Re-target the inner-rim groups of a meniscus projector onto a wall ``h_cut`` thick.

    Where the target is thinner than ``h_cut`` (:func:`vertex_thickness`; faces all of whose
    vertices are thinner) its superior, inferior and inner-rim faces are left out of the
    projection targets and a wall (:func:`wall_surface`) between the superior and inferior
    iso-lines ``thickness = h_cut`` takes the inner rim's place; elsewhere (a blunt inner rim)
    the inner rim stays on the target's inner-rim part.

    Parameters
    ----------
    proj : kneeprep.geometry.morph._Projector
        Projector of a meniscus template (closed target); its ``groups`` are replaced in a
        copy.
    tgt : kneeprep.geometry.morph.Surface
        The target.
    face_lab : ndarray, shape (nf,)
        Part index (into ``parts``) of every target face.
    parts : sequence of str
        Part names (the template's face parts: superior, inferior, inner_rim, ...).
    h_cut : float
        Thickness of the target at the wall (mm, > 0).
    bulge : float
        See :func:`wall_surface`.
    min_piece : float
        Iso-line pieces shorter than this (mm) are ignored.

    Returns
    -------
    proj : _Projector
        A copy with the new groups (or the input when no wall is built).
    info : dict
        ``wall`` (Surface or None), ``top_length_mm``, ``bottom_length_mm``, ``thin_faces``
        (faces left out), ``skipped`` (reason) if nothing changed.
    """
    import copy
    from kneeprep.geometry.morph import Polyline, Surface, _face_edges
    if h_cut <= 0:
        raise ValueError(f"cut_inner_rim: h_cut={h_cut}, expected > 0 mm")
    parts = list(parts)
    i_sup, i_inf, i_rim = (parts.index(k) for k in ("superior", "inferior", "inner_rim"))
    tau, d_sup, d_inf = vertex_thickness(tgt.v, tgt.f, face_lab, i_sup, i_inf, True)
    # the iso-line through the superior, inferior and inner-rim faces; a face belongs to the
    # top line when its vertices are nearer the superior part than the inferior one
    fm = np.isin(face_lab, [i_sup, i_inf, i_rim])
    upper = (d_sup[tgt.f] - d_inf[tgt.f]).mean(1) < 0
    lines = {}
    for key, m in (("superior", fm & upper), ("inferior", fm & ~upper)):
        lines[key] = [P for P in iso_line(tgt.v, tgt.f[m], tau, h_cut)
                      if _length(P) >= min_piece]
    W, F = wall_surface(lines["superior"], lines["inferior"],
                        tgt.subset(face_lab == i_rim).closest if (face_lab == i_rim).sum() >= 2
                        else tgt.closest, bulge, max_rung=3.0 * h_cut)
    if len(F) < 2:
        return proj, dict(wall=None, skipped=f"no wall at thickness {h_cut} mm")
    wall = Surface(W, F)
    thin = (tau[tgt.f].max(1) < h_cut) & np.isin(face_lab, [i_sup, i_inf, i_rim])
    lab = np.where(thin, -1, face_lab)
    e, fa, fb = _face_edges(tgt.f)

    def part_line(pa, extra):
        m = ((lab[fa] == pa) & (lab[fb] == i_rim)) | ((lab[fa] == i_rim) & (lab[fb] == pa))
        a = [tgt.v[e[m, 0]]] + [P[:-1] for P in extra]
        b = [tgt.v[e[m, 1]]] + [P[1:] for P in extra]
        return Polyline(np.concatenate(a), np.concatenate(b)).closest

    rim = lab == i_rim
    rim_surf = Surface(np.vstack([tgt.v, W]), np.vstack([tgt.f[rim], F + len(tgt.v)]))
    new = {"superior": (lab == i_sup), "inferior": (lab == i_inf)}
    pr = copy.copy(proj); pr.groups = dict(proj.groups)
    for key, (idx, fn) in proj.groups.items():
        ks = set(key.split("+"))
        if ks == {"inner_rim", "superior"}:
            pr.groups[key] = (idx, part_line(i_sup, lines["superior"]))
        elif ks == {"inner_rim", "inferior"}:
            pr.groups[key] = (idx, part_line(i_inf, lines["inferior"]))
        elif ks == {"inner_rim"}:
            pr.groups[key] = (idx, rim_surf.closest)
        elif len(ks) == 1 and next(iter(ks)) in new and new[next(iter(ks))].sum() >= 4:
            pr.groups[key] = (idx, tgt.subset(new[next(iter(ks))]).closest)
    info = dict(wall=wall, face_surfaces={"inner_rim": rim_surf}, h_cut_mm=float(h_cut),
                bulge=float(bulge),
                top_length_mm=sum(map(_length, lines["superior"])),
                bottom_length_mm=sum(map(_length, lines["inferior"])),
                thin_faces=int(thin.sum()))
    return pr, info


def lift_inner_rim(X: np.ndarray, G: np.ndarray, proj, h_cut: float = 0.6,
                   max_frac: float = 0.5, respace: bool = False, elements=None,
                   guard: float | None = None):
    """Move a projected meniscus mesh's inner rim outward to where the mesh is ``h_cut``
    thick, and re-target the inner-rim groups of its projector onto the moved rim.

    Works on the mesh itself (after the guarded projection), station by station: the height
    of the inner-rim column (j = 0) is h0 = |top - bottom|, that of the next column (j = 1)
    h1; where h0 < ``h_cut`` the column's top and bottom nodes move along their radial edges
    toward the j = 1 nodes by the fraction s that makes the linearly interpolated height
    ``h_cut`` (s <= ``max_frac``), the column's inner nodes evenly between them.  The moved
    inner-rim face (its quads split into triangles) becomes the target of the inner-rim face
    nodes, the polylines through the moved top / bottom rim nodes (along the arc) the target
    of the inner-rim edge nodes; the other groups are unchanged.

    Parameters
    ----------
    X : ndarray, shape (n, 3)
        Nodes (mm) after the projection onto the target.
    G : ndarray, shape (nh + 1, nr + 1, nc + 1)
        Node grid (:func:`kneeprep.geometry.meniscus_fit.meniscus_grid`).
    proj : kneeprep.geometry.morph._Projector
        The meniscus projector (groups keyed by the part names).
    h_cut : float
        Target height of the inner-rim column (mm, > 0).
    max_frac : float
        Largest move, as a fraction of the inner column's radial edges (0..1).

    Returns
    -------
    X : ndarray, shape (n, 3)
        Moved nodes.
    proj : _Projector
        A copy with the re-targeted inner-rim groups.
    info : dict
        ``wall`` (Surface of the moved inner-rim face), ``stations_lifted``, ``h0_mm`` (the
        column heights before, per station), ``shift_frac`` (s per station).
    """
    import copy
    from kneeprep.geometry.morph import Polyline, Surface
    if h_cut <= 0 or not 0 <= max_frac <= (G.shape[1] - 1 if respace else 1):
        raise ValueError(f"lift_inner_rim: h_cut={h_cut} (> 0 mm), max_frac={max_frac} (0..1; "
                         f"with respace 0..n_radial)")
    X = np.array(X, float)
    nh, nr = G.shape[0] - 1, G.shape[1] - 1
    h0 = np.linalg.norm(X[G[nh, 0]] - X[G[0, 0]], axis=1)
    X_in = X.copy()
    if respace:
        # station grid re-parametrised along j: u* = first index position (linear between
        # the columns) where the height reaches h_cut (<= max_frac columns), the columns
        # re-spaced evenly in index between u* and the periphery
        H = np.linalg.norm(X[G[nh]] - X[G[0]], axis=2)  # (nr + 1, nc + 1)
        jj = np.arange(nr + 1, dtype=float)
        s = np.zeros(G.shape[2])
        for i in range(G.shape[2]):
            h = H[:, i]
            if h[0] >= h_cut:
                continue
            up = np.flatnonzero(h >= h_cut)
            if len(up) == 0:
                u = max_frac
            else:
                b = up[0]; a = b - 1
                u = a + (h_cut - h[a]) / max(h[b] - h[a], 1e-12)
            s[i] = min(u, max_frac)
            if s[i] <= 0:
                continue
            un = s[i] + (nr - s[i]) * jj / nr
            col = X[G[:, :, i]]  # (nh + 1, nr + 1, 3)
            new = np.stack([np.stack([np.interp(un, jj, col[k, :, c]) for c in range(3)], -1)
                            for k in range(nh + 1)])
            X[G[:, :, i].ravel()] = new.reshape(-1, 3)
        w = np.linspace(0, 1, nh + 1)[:, None, None]
        top, bot = X[G[nh, 0]], X[G[0, 0]]
        X[G[:, 0].ravel()] = ((1 - w) * bot[None] + w * top[None]).reshape(-1, 3)
    else:
        top0, bot0 = X[G[nh, 0]], X[G[0, 0]]
        top1, bot1 = X[G[nh, 1]], X[G[0, 1]]
        h1 = np.linalg.norm(top1 - bot1, axis=1)
        s = np.where((h0 < h_cut) & (h1 > h0 + 1e-9),
                     (h_cut - h0) / np.maximum(h1 - h0, 1e-9), 0.0)
        s = np.clip(s, 0.0, max_frac)
        top = top0 + s[:, None] * (top1 - top0); bot = bot0 + s[:, None] * (bot1 - bot0)
        w = np.linspace(0, 1, nh + 1)[:, None, None]
        X[G[:, 0].ravel()] = ((1 - w) * bot[None] + w * top[None]).reshape(-1, 3)
    n_back = 0
    if guard is not None and elements is not None:
        # stations whose elements' scaled Jacobian fell below min(before, guard) go back
        from kneeprep.geometry.morph import _scaled_jacobian
        sj0 = _scaled_jacobian(X_in, elements)
        st_of = _station_of_elements(G, len(elements))
        for _ in range(G.shape[2]):
            sj1 = _scaled_jacobian(X, elements)
            bad = (sj1 < np.minimum(sj0, guard)) & (sj1 < sj0 - 1e-9)
            if not bad.any():
                break
            back = np.unique(np.concatenate([st_of[bad], st_of[bad] + 1]))
            back = back[s[back] > 0] if (s[back] > 0).any() else back
            if not (s[back] > 0).any():
                break
            nodes = G[:, :, back].ravel()
            X[nodes] = X_in[nodes]; s[back] = 0.0; n_back += len(back)
    # the moved inner-rim face: quads (k, i) of the j = 0 grid, two triangles each
    g = G[:, 0]  # (nh + 1, nc + 1)
    a = g[:-1, :-1].ravel(); b = g[:-1, 1:].ravel(); c = g[1:, 1:].ravel(); d = g[1:, :-1].ravel()
    F = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    used, inv = np.unique(F, return_inverse=True)
    wall = Surface(X[used], inv.reshape(-1, 3))
    top_line = Polyline(top[:-1], top[1:]); bot_line = Polyline(bot[:-1], bot[1:])
    pr = copy.copy(proj); pr.groups = dict(proj.groups)
    for key, (idx, fn) in proj.groups.items():
        ks = set(key.split("+"))
        if "inner_rim" not in ks:
            continue
        if "superior" in ks:
            pr.groups[key] = (idx, top_line.closest)
        elif "inferior" in ks:
            pr.groups[key] = (idx, bot_line.closest)
        else:
            pr.groups[key] = (idx, wall.closest)
    info = dict(wall=wall, face_surfaces={"inner_rim": wall}, h_cut_mm=float(h_cut),
                stations_lifted=int((s > 0).sum()), stations_guarded_back=int(n_back),
                h0_mm=h0.tolist(), shift_frac=s.tolist())
    return X, pr, info


def _station_of_elements(G, n_elements):
    """Station index i (0..nc-1, the element's lower station) of every element of a
    structured meniscus block (element e -> (k, j, i) = unravel(e, (nh, nr, nc)))."""
    nh, nr, nc = G.shape[0] - 1, G.shape[1] - 1, G.shape[2] - 1
    if n_elements != nh * nr * nc:
        raise MeshError(f"meniscus block: {n_elements} elements, expected {nh * nr * nc}")
    return np.unravel_index(np.arange(n_elements), (nh, nr, nc))[2]


def _lift(X, cols0, cols1, h_cut, max_frac):
    """Columns cols0 (m, nh + 1) of node ids, bottom -> top, moved toward their neighbour
    columns cols1 to where the linearly interpolated column height is ``h_cut``; in place.
    Returns the fraction s (m,) moved."""
    top0, bot0 = X[cols0[:, -1]], X[cols0[:, 0]]
    top1, bot1 = X[cols1[:, -1]], X[cols1[:, 0]]
    h0 = np.linalg.norm(top0 - bot0, axis=1); h1 = np.linalg.norm(top1 - bot1, axis=1)
    s = np.where((h0 < h_cut) & (h1 > h0 + 1e-9), (h_cut - h0) / np.maximum(h1 - h0, 1e-9), 0.0)
    s = np.clip(s, 0.0, max_frac)
    top = top0 + s[:, None] * (top1 - top0); bot = bot0 + s[:, None] * (bot1 - bot0)
    w = np.linspace(0, 1, cols0.shape[1])[None, :, None]
    X[cols0.ravel()] = ((1 - w) * bot[:, None] + w * top[:, None]).reshape(-1, 3)
    return s


def _grid_surface(X, g):
    """Surface of the quads of a node grid g (a, b) (two triangles each)."""
    from kneeprep.geometry.morph import Surface
    a = g[:-1, :-1].ravel(); b = g[:-1, 1:].ravel(); c = g[1:, 1:].ravel(); d = g[1:, :-1].ravel()
    F = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    used, inv = np.unique(F, return_inverse=True)
    return Surface(X[used], inv.reshape(-1, 3))


def _points(P0):
    """Closest-point function onto a fixed point set P0 (k, 3)."""
    from scipy.spatial import cKDTree
    P0 = np.array(P0, float); tree = cKDTree(P0)

    def closest(P):
        d, i = tree.query(np.atleast_2d(P))
        return P0[i], d, i
    return closest


def _line(X, ids):
    from kneeprep.geometry.morph import Polyline
    P = X[np.asarray(ids)]
    return Polyline(P[:-1], P[1:])


def lift_rim_and_ends(X: np.ndarray, G: np.ndarray, proj, h_cut: float = 0.6,
                      max_frac: float = 0.5, ends: bool = True, rim: bool = True):
    """:func:`lift_inner_rim` for the inner rim and (``ends``) the two end caps.

    The end caps (stations i = 0 and i = nc) are thin lens-shaped horn tips on the targets;
    each of their columns (j fixed, bottom -> top) moves along the arc toward the next
    station to where the interpolated height is ``h_cut`` (at most ``max_frac`` of the
    station spacing).  Afterwards every group of the projector that contains an end cap or
    the inner rim slides on the mesh's own moved face (face nodes) or on the polyline through
    its moved nodes (edge nodes: the grid line of the edge).

    Returns (X, proj, info) like :func:`lift_inner_rim`.
    """
    import copy
    if h_cut <= 0 or not 0 <= max_frac <= 1:
        raise ValueError(f"lift_rim_and_ends: h_cut={h_cut} (> 0 mm), max_frac={max_frac}")
    X = np.array(X, float)
    nh, nr, nc = G.shape[0] - 1, G.shape[1] - 1, G.shape[2] - 1
    info = dict(h_cut_mm=float(h_cut))
    if rim:
        s = _lift(X, G[:, 0].T, G[:, 1].T, h_cut, max_frac)
        info["rim_stations_lifted"] = int((s > 0).sum())
    if ends:
        for name, i0, i1 in (("anterior", 0, 1), ("posterior", nc, nc - 1)):
            s = _lift(X, G[:, :, i0].T, G[:, :, i1].T, h_cut, max_frac)
            info[f"{name}_end_columns_lifted"] = int((s > 0).sum())
    faces = {"inner_rim": _grid_surface(X, G[:, 0])}
    if ends:
        faces["anterior_horn_end"] = _grid_surface(X, G[:, :, 0])
        faces["posterior_horn_end"] = _grid_surface(X, G[:, :, nc])
    # edge lines: (part a, part b) -> grid line
    lines = {frozenset(("inner_rim", "superior")): G[nh, 0], frozenset(("inner_rim", "inferior")): G[0, 0]}
    if ends:
        for e, i in (("anterior_horn_end", 0), ("posterior_horn_end", nc)):
            lines[frozenset((e, "superior"))] = G[nh, :, i]
            lines[frozenset((e, "inferior"))] = G[0, :, i]
            lines[frozenset((e, "inner_rim"))] = G[:, 0, i]
            lines[frozenset((e, "periphery"))] = G[:, nr, i]
    pr = copy.copy(proj); pr.groups = dict(proj.groups)
    for key, (idx, fn) in proj.groups.items():
        ks = frozenset(key.split("+"))
        if not ks & set(faces):
            continue
        if len(ks) == 1:
            pr.groups[key] = (idx, faces[next(iter(ks))].closest)
        elif ks in lines:
            pr.groups[key] = (idx, _line(X, lines[ks]).closest)
        else:  # a corner of the block: stays where it is
            pr.groups[key] = (idx, _points(X[idx]))
    info["wall"] = faces["inner_rim"]
    info["face_surfaces"] = faces
    return X, pr, info

"""Meniscus horn tips: the columns of the last stations fitted to the target's thickness (S8-H1).

After the horn re-layout (:mod:`kneeprep.geometry.meniscus_horn`, "keep" ends: stations
re-spaced, columns partly upright, carried on toward the tip) the top and bottom nodes of the
last stations are where the old mesh's layers were, moved along the horn.  The lenhart2015
lateral posterior horn tapers toward its tip (its underside rises), so the bottom nodes of the
last stations end up *below* the target: lenhart2015 lateral, exact target, cap bottom edge
(height layer 0, radial 3-7, last station) 0.40-0.75 mm from its projection target after the
re-layout.  The guarded projection then leaves them there (moving one node up to the target
squashes the bottom element of its column), and they set the mesh's maximum distance
(docs/meshing.md, "Session 8: lenhart2015 menisci (S8-H1)").

:func:`fit_tip_columns` moves whole columns instead: for each station of the horn's last ones
and each interior radial column, the line through the column's mid-height node along the
column (bottom -> top node) is cut with the target; the column's bottom and top nodes go to
the first crossings below / above the mid node and the nodes in between follow linearly
(node k moves by (1 - k / nh) x the bottom's move + k / nh x the top's), so the column is
stretched or shortened along itself and its elements keep their shape along the arc.  A
station is kept only if no element next to it falls below min(its scaled Jacobian before,
``guard``); otherwise half and a quarter of the move are tried.  On by default
(``morph.MENISCUS_TIP_COLUMNS`` 8 stations, ``TIP_FLOOR`` 0.25): lenhart2015 lateral max 0.52
-> 0.485 mm (every target met), 1e-3 mm noise seeds 0-2: 6 -> 5 unmet; the other meniscus
meshes have no "keep" end and are unchanged.

:func:`closest_forward` (``morph.MENISCUS_NONRIGID_CLOSEST``, on since S9-H1): the registration's forward
correspondences on the closest target point instead of the nearest target vertex.  Measured:
1e-3 mm noise moves the registered lenhart2015 lateral mesh by 0.11 / 0.70 mm (median / max)
instead of 0.36 / 1.75 mm; over the 6 meniscus targets 18 noisy meshes 23 -> 14 unmet, but the
6 exact ones 0 -> 5, so it stayed off (docs/meshing.md, S8-H1); with the noise-stable control
points and the S9-H1 settings it is on (docs/meshing.md, S9-H1).
"""
from __future__ import annotations

import numpy as np


def _column_hits(tm, P: np.ndarray, D: np.ndarray):
    """Distances along +D and -D from P to the first crossing with the mesh tm (inf = none)."""
    n = len(P)
    up = np.full(n, np.inf); dn = np.full(n, np.inf)
    for sign, out in ((1.0, up), (-1.0, dn)):
        loc, ri, _ = tm.ray.intersects_location(P, sign * D, multiple_hits=True)
        if len(ri):
            t = ((loc - P[ri]) * (sign * D[ri])).sum(1)
            for r, tt in zip(ri, t):
                if 1e-9 < tt < out[r]:
                    out[r] = tt
    return up, dn


def _nearest_facing_hit(tm, P: np.ndarray, D: np.ndarray, facing: float):
    """Signed distance t along D (either way) from P to the nearest crossing with tm whose
    triangle normal n has sign(n . D) = ``facing`` (inf = none)."""
    n = len(P)
    best = np.full(n, np.inf)
    fn = np.asarray(tm.face_normals)
    for sign in (1.0, -1.0):
        loc, ri, ti = tm.ray.intersects_location(P, sign * D, multiple_hits=True)
        if len(ri):
            t = ((loc - P[ri]) * D[ri]).sum(1)
            ok = (fn[ti] * D[ri]).sum(1) * facing > 0
            for r, tt, o in zip(ri, t, ok):
                if o and abs(tt) < abs(best[r]):
                    best[r] = tt
    return best


def column_moves(X: np.ndarray, G: np.ndarray, stations, target, max_mm: float = 1.0,
                 radial=None, from_ends: bool = False):
    """Bottom / top moves that put columns' end nodes onto the target along the column.

    Parameters
    ----------
    X : ndarray, shape (n, 3)
        Nodes (mm).
    G : ndarray, int, shape (nh + 1, nr + 1, nc + 1)
        Node grid (:func:`kneeprep.geometry.meniscus_fit.meniscus_grid`).
    stations : sequence of int
        Station indices i.
    target : object with ``v`` (m, 3) and ``f`` (k, 3), or ``vertices`` / ``faces``
        Closed target surface (mm).
    max_mm : float
        A column end farther than this from its crossing (or with no crossing, or whose mid
        node is outside the target) is not moved.
    radial : sequence of int, optional
        Radial columns j considered (default 1 .. nr - 1: the inner-rim column has its own
        step, :mod:`kneeprep.geometry.meniscus_rim`, and the peripheral wall runs along the
        column).
    from_ends : bool
        Instead of the crossings next to the mid node (which must be inside the target): each
        end node goes to the crossing of the column line nearest to it (either way) with a
        face turned its way (bottom: normal against the column, top: along it), so a column
        whose middle is outside (a cap over a tapering tip) moves too.

    Returns
    -------
    dict
        (i, j) -> (bottom move (3,), top move (3,)) for the columns that move.
    """
    import trimesh
    nh, nr = G.shape[0] - 1, G.shape[1] - 1
    v = np.asarray(getattr(target, "v", None) if hasattr(target, "v") else target.vertices,
                   float)
    f = np.asarray(getattr(target, "f", None) if hasattr(target, "f") else target.faces)
    tm = trimesh.Trimesh(v, f, process=False)
    radial = list(range(1, nr)) if radial is None else list(radial)
    keys, P, D, B, T = [], [], [], [], []
    for i in stations:
        for j in radial:
            b, t = X[G[0, j, i]], X[G[nh, j, i]]
            d = t - b
            h = np.linalg.norm(d)
            if h < 1e-9:
                continue
            keys.append((i, j)); P.append(X[G[nh // 2, j, i]]); D.append(d / h)
            B.append(b); T.append(t)
    out = {}
    if not keys:
        return out
    P = np.array(P); D = np.array(D); B = np.array(B); T = np.array(T)
    if from_ends:  # each end to the nearest crossing of the target's face on its side
        mb = _nearest_facing_hit(tm, B, D, -1.0)
        mt = _nearest_facing_hit(tm, T, D, 1.0)
        for n, key in enumerate(keys):
            if not (np.isfinite(mb[n]) and np.isfinite(mt[n])) \
                    or max(abs(mb[n]), abs(mt[n])) > max_mm:
                continue
            out[key] = (mb[n] * D[n], mt[n] * D[n])
        return out
    inside = tm.contains(P)
    up, dn = _column_hits(tm, P, D)
    for n, key in enumerate(keys):
        if not inside[n] or not np.isfinite(up[n]) or not np.isfinite(dn[n]):
            continue
        nb = P[n] - dn[n] * D[n]; nt = P[n] + up[n] * D[n]
        db, dt = nb - B[n], nt - T[n]
        if np.linalg.norm(db) > max_mm or np.linalg.norm(dt) > max_mm:
            continue
        out[key] = (db, dt)
    return out


def fit_tip_columns(X: np.ndarray, G: np.ndarray, end: str, target, n_stations: int,
                    elements: np.ndarray, guard: float = 0.5, max_mm: float = 1.0,
                    fractions=(1.0, 0.5, 0.25), which: str = "both", radial=None,
                    floor: float | None = None, from_ends: bool = False):
    """Fit the columns of a horn's last stations to the target's thickness along themselves.

    Parameters
    ----------
    X : ndarray, shape (n, 3)
        Nodes (mm).
    G : ndarray, int, shape (nh + 1, nr + 1, nc + 1)
        Node grid; station nc is the posterior end cap, 0 the anterior one.
    end : {"posterior", "anterior"}
    target : closed target surface (``v`` / ``f`` or ``vertices`` / ``faces``).
    n_stations : int
        The last ``n_stations`` stations of the end, the end cap included (1 <= value <= nc).
    elements : ndarray, int, shape (nh * nr * nc, 8)
        The block's elements (for the guard).
    guard : float or None
        A station's move is undone (then tried at the next ``fractions``) if an element next
        to it ends below min(its scaled Jacobian before the step, ``guard``); None = no guard.
    max_mm : float
        See :func:`column_moves`.
    fractions : sequence of float
        Parts of the move tried in turn per station.
    which : {"both", "bottom", "top"}
        Which column ends go onto the target (the other stays).
    radial : sequence of int, optional
        See :func:`column_moves`.
    floor : float, optional
        With ``guard``: an element may also end anywhere at or above ``floor`` (the later
        untangling, optimisation and quality search work on it).
    from_ends : bool
        See :func:`column_moves`.

    Returns
    -------
    X : ndarray, shape (n, 3)
    info : dict
        ``stations_moved``, ``columns_moved``, ``stations_guarded`` (no fraction passed),
        ``max_move_mm``.
    """
    from kneeprep.geometry.meniscus_rim import station_of_elements
    from kneeprep.geometry.morph import _scaled_jacobian
    nh, nr, nc = G.shape[0] - 1, G.shape[1] - 1, G.shape[2] - 1
    if end not in ("posterior", "anterior"):
        raise ValueError(f"fit_tip_columns: end={end!r} (expected 'posterior' or 'anterior')")
    if not 1 <= n_stations <= nc:
        raise ValueError(f"fit_tip_columns: n_stations={n_stations} (expected 1..{nc})")
    if which not in ("both", "bottom", "top"):
        raise ValueError(f"fit_tip_columns: which={which!r} (expected 'both', 'bottom', 'top')")
    X = np.array(X, float)
    stations = (list(range(nc - n_stations + 1, nc + 1)) if end == "posterior"
                else list(range(n_stations - 1, -1, -1)))
    st = station_of_elements(G, len(elements))
    sj0 = _scaled_jacobian(X, elements)
    w = (np.arange(nh + 1) / nh)[:, None]
    n_st = n_col = n_guard = 0
    big = 0.0
    for i in stations:  # from the kept side out to the cap
        mv = column_moves(X, G, [i], target, max_mm, radial, from_ends)
        if not mv:
            continue
        near = np.flatnonzero((st == i) | (st == i - 1))
        for fr in fractions:
            Y = X.copy()
            for (_, j), (db, dt) in mv.items():
                db = db if which != "top" else 0 * db
                dt = dt if which != "bottom" else 0 * dt
                Y[G[:, j, i]] += fr * ((1 - w) * db + w * dt)
            s1 = _scaled_jacobian(Y, elements[near])
            ok = bool(s1.min() > 0)
            if guard is not None:
                lim = np.minimum(sj0[near], guard) - 1e-12
                if floor is not None:
                    lim = np.minimum(lim, floor)
                ok = ok and bool((s1 >= lim).all())
            if ok:
                X = Y; n_st += 1; n_col += len(mv)
                big = max(big, fr * max(max(np.linalg.norm(a), np.linalg.norm(b))
                                        for a, b in mv.values()))
                break
        else:
            n_guard += 1
    return X, dict(end=end, stations_moved=n_st, columns_moved=n_col, stations_guarded=n_guard,
                   max_move_mm=float(big))


#: :func:`fit_tip_columns_of` (morph hook): ``guard`` / ``floor`` / ``max_mm`` of
#: :func:`fit_tip_columns` (lenhart2015 lateral, 8 stations: floor 0.25 / 0.3 meet the max
#: distance on the exact target, 0.2 / 0.35 do not; docs/meshing.md, S8-H1).  ``max_mm`` 1.5
#: since S9-H1: on the noise-stable registration the posterior cap's columns of lenhart2015
#: lateral are 1.0-1.5 mm from their crossings along the column (max 0.61 -> 0.57 mm)
TIP_GUARD = 0.5
TIP_FLOOR = 0.25
TIP_MAX_MM = 1.5
#: :func:`fit_tip_columns_of`: the column ends moved ("both", "bottom", "top")
TIP_WHICH = "both"
#: :func:`fit_tip_columns_of`: also the ends the horn step left as they were, their last
#: TIP_UNMOVED_STATIONS stations (0 = the hook's count), with TIP_UNMOVED_FLOOR as ``floor``
TIP_UNMOVED_ENDS = False
TIP_UNMOVED_STATIONS = 0
TIP_UNMOVED_FLOOR = 0.25
#: ... and with ``from_ends`` / these radial columns (None = 1 .. nr - 1)
TIP_UNMOVED_FROM_ENDS = False
TIP_UNMOVED_RADIAL = None


def fit_tip_columns_of(X, G, horn_info: dict, target, elements, n_stations: int,
                       cut_ends: bool = False):
    """:func:`fit_tip_columns` at the ends the horn step re-placed in "keep" mode (the cut
    ends too with ``cut_ends``; every other end too with ``TIP_UNMOVED_ENDS``), each end's
    figures stored as ``horn_info[end]["tip_columns"]``.

    Returns
    -------
    X : ndarray, shape (n, 3)
    moved : bool
        Whether any column moved.
    """
    moved = False
    for e in ("anterior", "posterior"):
        inf = horn_info.get(e)
        if inf is None:
            continue
        if e in horn_info.get("ends_moved", []):
            if inf.get("cap_mode") != "keep" and not cut_ends:
                continue
        elif not TIP_UNMOVED_ENDS:
            continue
        else:
            X, inf["tip_columns"] = fit_tip_columns(
                X, G, e, target, int(TIP_UNMOVED_STATIONS or n_stations), elements,
                guard=TIP_GUARD, max_mm=TIP_MAX_MM, which=TIP_WHICH, floor=TIP_UNMOVED_FLOOR,
                from_ends=TIP_UNMOVED_FROM_ENDS, radial=TIP_UNMOVED_RADIAL)
            moved = moved or inf["tip_columns"]["columns_moved"] > 0
            continue
        X, inf["tip_columns"] = fit_tip_columns(X, G, e, target, int(n_stations), elements,
                                                guard=TIP_GUARD, max_mm=TIP_MAX_MM,
                                                which=TIP_WHICH, floor=TIP_FLOOR)
        moved = moved or inf["tip_columns"]["columns_moved"] > 0
    return X, moved


def closest_forward(tgt, Y: np.ndarray, Yn: np.ndarray, fwd: np.ndarray, ok: np.ndarray,
                    cos_min: float = 0.3):
    """Forward correspondences of the registration on the closest target point.

    The registration (:func:`kneeprep.geometry.morph.nonrigid`) pulls each template boundary
    node toward its nearest target *vertex* with a compatible normal: a discrete choice, so a
    1e-3 mm perturbation of the target flips some of them (lenhart2015 lateral meniscus: 16 of
    1218 after the first iteration, 407 after the tenth) and the registered mesh moves by a
    median 0.36 mm (max 1.75 mm).  Here a node whose closest target point lies on a triangle
    facing its own way (normals within acos(``cos_min``)) takes that point instead; the
    others keep ``fwd``.

    Parameters
    ----------
    tgt : kneeprep.geometry.morph.Surface
    Y, Yn : ndarray, shape (k, 3)
        Boundary nodes and their unit normals.
    fwd : ndarray, shape (k, 3)
        Vertex correspondences (displacements).
    ok : ndarray, bool, shape (k,)
        Which of them are usable.
    cos_min : float

    Returns
    -------
    fwd : ndarray, shape (k, 3)
    ok : ndarray, bool, shape (k,)
    """
    from kneeprep.geometry.morph import face_normals
    q, _, fi = tgt.closest(Y)
    good = (face_normals(tgt.v, tgt.f)[fi] * Yn).sum(1) > cos_min
    return np.where(good[:, None], q - Y, fwd), ok | good


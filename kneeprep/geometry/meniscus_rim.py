"""Meniscus inner rim: kept on its projected face, lifted where it is thin (session 5).

The segmented meniscus ends at its inner edge in a thin wedge tip (lenhart2015 medial: 0.45 mm
thick 0.35 mm from the tip).  With the "project" fit the template's inner-rim column (radial
index j = 0) follows the tip down to a few tenths of a mm, so its vertical edges (1/4 of that
height with 4 element layers) are 0.08-0.11 mm long against 1.2-1.5 mm circumferential edges:
aspect ratios 12-17 (docs/meshing.md, "Session 5, menisci").

:func:`lift_inner_rim` runs after the guarded projection.  Station by station (the
(n_radial + 1) x (n_height + 1) cross-section grid i of the structured block) it takes the
column heights h(j) = |top node - bottom node| of the radial columns j = 0..n_radial; where
the inner-rim column is lower than ``h_rim`` it finds the first position u* (in column index,
linear between columns) where h reaches ``h_rim`` (at most ``max_shift`` columns in) and
re-spaces the station's columns evenly in index between u* and the periphery (each new column
linearly interpolated between its two neighbouring old columns, so the top and bottom nodes
stay on the chords of the projected faces); the inner-rim column's inner nodes go evenly
between its new top and bottom node.  A station whose re-spacing lowers an element's scaled
Jacobian below min(its value, ``guard``) keeps its nodes.  Afterwards the inner-rim nodes
slide on the mesh's own moved inner face (a wall inside the target) and the inner-rim edge
nodes on the polylines through the moved top / bottom rim nodes; every other node still goes
onto the target.  The wedge tip beyond the wall is left out of the mesh: distances and
volumes are still measured against the whole target.

Measured (docs/meshing.md): on the four test meshes and the sample specimen the re-targeting
does the work -- after the guarded projection few inner columns are lower than 0.6 mm (0-8
stations moved), but without this step the smoothing and optimisation, sliding the inner-rim
nodes on the target's jagged inner-rim sliver, bunched them at one end of their column
(vertical edges 0.38 / 0.17 / 0.12 / 0.08 mm); on the mesh's own projected face they stay even.
"""
from __future__ import annotations

import copy

import numpy as np

from kneeprep.errors import MeshError


def station_of_elements(G: np.ndarray, n_elements: int) -> np.ndarray:
    """Station index of every element of a structured meniscus block.

    Parameters
    ----------
    G : ndarray, int, shape (nh + 1, nr + 1, nc + 1)
        Node grid (:func:`kneeprep.geometry.meniscus_fit.meniscus_grid`).
    n_elements : int
        Number of elements (must be nh * nr * nc).

    Returns
    -------
    ndarray, int, shape (n_elements,)
        i (0..nc - 1) of element e -> (k, j, i) = unravel(e, (nh, nr, nc)); the element lies
        between stations i and i + 1.
    """
    nh, nr, nc = G.shape[0] - 1, G.shape[1] - 1, G.shape[2] - 1
    if n_elements != nh * nr * nc:
        raise MeshError(f"meniscus block: {n_elements} elements, expected {nh * nr * nc} for a "
                        f"{nc} x {nr} x {nh} grid")
    return np.unravel_index(np.arange(n_elements), (nh, nr, nc))[2]


def respace_station(col: np.ndarray, h_rim: float, max_shift: float):
    """Re-space one station's radial columns so the inner one is ``h_rim`` high.

    Parameters
    ----------
    col : ndarray, shape (nh + 1, nr + 1, 3)
        Station grid (k height bottom -> top, j radial inner rim -> periphery), mm.
    h_rim : float
        Wanted height of the inner column (mm, > 0).
    max_shift : float
        Largest shift of the inner column, in columns (0 < value <= nr).

    Returns
    -------
    new : ndarray, shape (nh + 1, nr + 1, 3)
        Column j at index position u* + (nr - u*) j / nr of the old grid (linear between old
        columns), the inner column's nodes evenly between its ends; ``col`` itself when the
        inner column is already ``h_rim`` high.
    u : float
        u* (0 = unchanged): the first position where the linearly interpolated height
        |top - bottom| reaches ``h_rim``, capped at ``max_shift``.
    """
    col = np.asarray(col, float)
    nh, nr = col.shape[0] - 1, col.shape[1] - 1
    h = np.linalg.norm(col[-1] - col[0], axis=1)
    if h[0] >= h_rim:
        return col, 0.0
    up = np.flatnonzero(h >= h_rim)
    if len(up) == 0:
        u = max_shift
    else:
        b = up[0]; a = b - 1
        u = a + (h_rim - h[a]) / max(h[b] - h[a], 1e-12)
    u = float(min(u, max_shift))
    jj = np.arange(nr + 1, dtype=float)
    un = u + (nr - u) * jj / nr
    new = np.stack([np.stack([np.interp(un, jj, col[k, :, c]) for c in range(3)], -1)
                    for k in range(nh + 1)])
    w = np.linspace(0, 1, nh + 1)[:, None]
    new[:, 0] = (1 - w) * new[0, 0] + w * new[-1, 0]
    return new, u


def _grid_surface(X: np.ndarray, g: np.ndarray):
    """Surface of the quads of the node grid g (a, b), two triangles each."""
    from kneeprep.geometry.morph import Surface
    a = g[:-1, :-1].ravel(); b = g[:-1, 1:].ravel(); c = g[1:, 1:].ravel(); d = g[1:, :-1].ravel()
    F = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    used, inv = np.unique(F, return_inverse=True)
    return Surface(X[used], inv.reshape(-1, 3))


def _polyline(P: np.ndarray):
    from kneeprep.geometry.morph import Polyline
    return Polyline(P[:-1], P[1:])


def lift_inner_rim(X: np.ndarray, G: np.ndarray, proj, elements: np.ndarray,
                   h_rim: float = 0.6, max_shift: float = 1.0, guard: float | None = 0.5):
    """Move a projected meniscus mesh's inner rim to where the mesh is ``h_rim`` high and
    re-target the inner-rim groups of its projector onto the moved rim.

    Parameters
    ----------
    X : ndarray, shape (n, 3)
        Nodes (mm) after the projection onto the target.
    G : ndarray, int, shape (nh + 1, nr + 1, nc + 1)
        Node grid (:func:`kneeprep.geometry.meniscus_fit.meniscus_grid`).
    proj : kneeprep.geometry.morph._Projector
        The meniscus projector; groups keyed by "+"-joined part names ("inner_rim",
        "inner_rim+superior", "inferior+inner_rim", ...).
    elements : ndarray, int, shape (nh * nr * nc, 8)
        The block's hex8 elements.
    h_rim : float
        Wanted height of the inner-rim column (mm, > 0).
    max_shift : float
        Largest shift of the inner rim, in radial columns (0 < value <= n_radial).
    guard : float or None
        A station goes back to its old nodes if its re-spacing lowers an element's scaled
        Jacobian below min(its old value, ``guard``); None = no guard.

    Returns
    -------
    X : ndarray, shape (n, 3)
        Moved nodes.
    proj : _Projector
        A shallow copy whose inner-rim groups slide on the moved inner face (face nodes) or
        on the polylines through the moved top / bottom rim nodes (edge nodes, corners
        included); the other groups are unchanged.
    info : dict
        ``face_surfaces`` ({"inner_rim": Surface of the moved inner face}), ``h_rim_mm``,
        ``stations_moved``, ``stations_guarded_back``, ``shift_columns`` (u* per station),
        ``inner_height_before_mm`` (per station).

    Raises
    ------
    ValueError
        ``h_rim`` <= 0 or ``max_shift`` outside (0, n_radial].
    """
    nh, nr, nc = G.shape[0] - 1, G.shape[1] - 1, G.shape[2] - 1
    if h_rim <= 0 or not 0 < max_shift <= nr:
        raise ValueError(f"lift_inner_rim: h_rim={h_rim} (expected > 0 mm), max_shift="
                         f"{max_shift} (expected 0 < value <= n_radial = {nr})")
    X_in = np.array(X, float)
    X = X_in.copy()
    h0 = np.linalg.norm(X[G[nh, 0]] - X[G[0, 0]], axis=1)
    u = np.zeros(nc + 1)
    for i in range(nc + 1):
        new, u[i] = respace_station(X[G[:, :, i]], h_rim, max_shift)
        if u[i] > 0:
            X[G[:, :, i].ravel()] = new.reshape(-1, 3)
    n_back = 0
    if guard is not None:
        from kneeprep.geometry.morph import _scaled_jacobian
        sj0 = _scaled_jacobian(X_in, elements)
        st = station_of_elements(G, len(elements))
        for _ in range(nc + 1):
            sj1 = _scaled_jacobian(X, elements)
            bad = (sj1 < np.minimum(sj0, guard)) & (sj1 < sj0 - 1e-9)
            if not bad.any():
                break
            back = np.unique(np.concatenate([st[bad], st[bad] + 1]))
            back = back[u[back] > 0]
            if len(back) == 0:
                break
            X[G[:, :, back].ravel()] = X_in[G[:, :, back].ravel()]
            u[back] = 0.0; n_back += len(back)
    wall = _grid_surface(X, G[:, 0])
    top = _polyline(X[G[nh, 0]]); bot = _polyline(X[G[0, 0]])
    pr = copy.copy(proj); pr.groups = dict(proj.groups)
    for key, (idx, fn) in proj.groups.items():
        ks = set(key.split("+"))
        if "inner_rim" not in ks:
            continue
        if "superior" in ks:
            pr.groups[key] = (idx, top.closest)
        elif "inferior" in ks:
            pr.groups[key] = (idx, bot.closest)
        else:
            pr.groups[key] = (idx, wall.closest)
    info = dict(face_surfaces={"inner_rim": wall}, h_rim_mm=float(h_rim),
                stations_moved=int((u > 0).sum()), stations_guarded_back=int(n_back),
                shift_columns=u.tolist(), inner_height_before_mm=h0.tolist())
    return X, pr, info

"""Digital topology of binary masks: simple points, Euler characteristic, and
topology-preserving (homotopic) filling and cutting that give a mask of genus 0.

Why: a label map's thin cartilage often comes out with handles (tunnels through a one-voxel
sheet, bridges between neighbouring rows of voxels) that the real tissue does not have; the
closed surface extracted from such a mask has genus > 0, and a genus-0 hex template cannot
follow a handle.  The repair here changes only the voxels needed to remove the handles.

Digital topology (Kong & Rosenfeld 1989, "Digital topology: introduction and survey",
CVGIP 48:357-393): the foreground is taken with 26-connectivity and the background with 6
(``fg26=True``), or the other way round (``fg26=False``).  A voxel is *simple* when adding or
removing it changes no topology (number of components, tunnels, cavities); the local test is
Bertrand & Malandain's (1994, "A new characterization of three-dimensional simple points",
Pattern Recognition Letters 15:169-175): for (26, 6) the foreground in the 26-neighbourhood
(centre excluded) has exactly one 26-component, and the background in the 18-neighbourhood
has exactly one 6-component 6-adjacent to the centre; for (6, 26) the roles swap.

* :func:`fill_tunnels`: start from the whole box (a ball, genus 0) and remove background
  voxels in order of decreasing distance from the mask while they are simple: what is left
  besides the mask are the plugs that close the tunnels (a one-voxel membrane where the
  tunnel is narrowest) and the cavities.
* :func:`cut_handles`: start from the deepest mask voxel and add mask voxels in order of
  decreasing depth while they are simple: the mask voxels left out cut the handles.
Both give a set of genus 0 (one component, no tunnel, no cavity).  Homotopic growth and
thinning of this kind are the voxel topology correction of e.g. Han, Xu & Prince 2002 (IEEE
Trans. Med. Imaging 21:109-121), here without their graph-based choice between the two.

Arrays are boolean (nx, ny, nz) in any index order; spacing (3,) in mm in the same order.
"""
from __future__ import annotations

import heapq

import numpy as np
from numba import njit

__all__ = ["euler_characteristic", "is_simple", "fill_tunnels", "cut_handles", "mask_genus"]


def _neighbour_tables():
    off = np.array([(a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1)])
    l1 = np.abs(off).sum(axis=1)
    n26 = np.zeros((27, 26), np.int64)
    n6 = np.zeros((27, 6), np.int64)
    c26 = np.zeros(27, np.int64)
    c6 = np.zeros(27, np.int64)
    for p in range(27):
        for q in range(27):
            if p == q:
                continue
            d = np.abs(off[p] - off[q])
            if d.max() == 1:
                n26[p, c26[p]] = q
                c26[p] += 1
                if d.sum() == 1:
                    n6[p, c6[p]] = q
                    c6[p] += 1
    return n26, c26, n6, c6, l1


_N26, _C26, _N6, _C6, _L1 = _neighbour_tables()


@njit(cache=True)
def _count_components(cube, val, use26, in18, need6, n26, c26, n6, c6, l1):
    """Components of the cube cells (27, centre 13 excluded) equal to ``val``; with ``in18``
    only the 18-neighbourhood, with ``need6`` only the components holding a 6-neighbour of
    the centre.  Adjacency 26 or 6 inside the cube."""
    seen = np.zeros(27, np.bool_)
    stack = np.empty(27, np.int64)
    count = 0
    for s in range(27):
        if s == 13 or seen[s] or cube[s] != val or (in18 and l1[s] == 3):
            continue
        seen[s] = True
        top = 0
        stack[0] = s
        top = 1
        has6 = False
        while top > 0:
            top -= 1
            p = stack[top]
            if l1[p] == 1:
                has6 = True
            m = c26[p] if use26 else c6[p]
            for t in range(m):
                q = n26[p, t] if use26 else n6[p, t]
                if q == 13 or seen[q] or cube[q] != val or (in18 and l1[q] == 3):
                    continue
                seen[q] = True
                stack[top] = q
                top += 1
        if has6 or not need6:
            count += 1
    return count


@njit(cache=True)
def _simple(X, i, j, k, fg26, n26, c26, n6, c6, l1):
    cube = np.empty(27, np.uint8)
    t = 0
    for a in range(-1, 2):
        for b in range(-1, 2):
            for c in range(-1, 2):
                cube[t] = X[i + a, j + b, k + c]
                t += 1
    if fg26:
        if _count_components(cube, 1, True, False, False, n26, c26, n6, c6, l1) != 1:
            return False
        return _count_components(cube, 0, False, True, True, n26, c26, n6, c6, l1) == 1
    if _count_components(cube, 0, True, False, False, n26, c26, n6, c6, l1) != 1:
        return False
    return _count_components(cube, 1, False, True, True, n26, c26, n6, c6, l1) == 1


def is_simple(mask: np.ndarray, index, fg26: bool = True) -> bool:
    """Whether voxel ``index`` (not on the array border) of boolean ``mask`` is simple:
    flipping it changes neither components, tunnels nor cavities (connectivity (26, 6) when
    ``fg26``, else (6, 26))."""
    i, j, k = (int(x) for x in index)
    if min(i, j, k) < 1 or i >= mask.shape[0] - 1 or j >= mask.shape[1] - 1 \
            or k >= mask.shape[2] - 1:
        raise ValueError(f"is_simple: voxel {index} is on the border of a {mask.shape} array")
    return bool(_simple(np.ascontiguousarray(mask, dtype=np.uint8), i, j, k, fg26,
                        _N26, _C26, _N6, _C6, _L1))


@njit(cache=True)
def _homotopic(X, cand, prio, fg26, remove, n26, c26, n6, c6, l1):
    """Flip candidate voxels of X (uint8, border cells never candidates) while they are
    simple, highest ``prio`` first; a non-simple candidate is retried whenever a neighbour
    flips.  ``remove``: flip 1 -> 0 (candidates must touch the complement to start), else
    0 -> 1.  Returns the number of flips."""
    nx, ny, nz = X.shape
    want = 1 if remove else 0  # the value a candidate has before its flip
    queued = np.zeros(X.shape, np.bool_)
    h = [(0.0, np.int64(0))]
    h.pop()
    for i in range(1, nx - 1):
        for j in range(1, ny - 1):
            for k in range(1, nz - 1):
                if not cand[i, j, k] or X[i, j, k] != want:
                    continue
                touch = False
                for a in range(-1, 2):
                    for b in range(-1, 2):
                        for c in range(-1, 2):
                            if X[i + a, j + b, k + c] != want:
                                touch = True
                if touch:
                    queued[i, j, k] = True
                    h.append((-prio[i, j, k], np.int64((i * ny + j) * nz + k)))
    heapq.heapify(h)
    flips = 0
    while len(h) > 0:
        _, idx = heapq.heappop(h)
        k = idx % nz
        j = (idx // nz) % ny
        i = idx // (ny * nz)
        queued[i, j, k] = False
        if X[i, j, k] != want:
            continue
        if not _simple(X, i, j, k, fg26, n26, c26, n6, c6, l1):
            continue
        X[i, j, k] = 1 - want
        flips += 1
        for a in range(-1, 2):
            for b in range(-1, 2):
                for c in range(-1, 2):
                    p, q, r = i + a, j + b, k + c
                    if (cand[p, q, r] and X[p, q, r] == want and not queued[p, q, r]
                            and 0 < p < nx - 1 and 0 < q < ny - 1 and 0 < r < nz - 1):
                        queued[p, q, r] = True
                        heapq.heappush(h, (-prio[p, q, r], np.int64((p * ny + q) * nz + r)))
    return flips


def _check(mask):
    m = np.asarray(mask)
    if m.ndim != 3 or m.dtype != bool:
        raise ValueError(f"expected a 3-D boolean mask, got {m.dtype} array of shape {m.shape}")
    if not m.any():
        raise ValueError("the mask is empty")
    return np.pad(m, 1)


def fill_tunnels(mask: np.ndarray, spacing=(1.0, 1.0, 1.0), fg26: bool = True,
                 allowed: np.ndarray | None = None, band_mm: float | None = 4.0) -> np.ndarray:
    """Smallest-distance superset of ``mask`` without tunnels or cavities.

    Parameters
    ----------
    mask : (nx, ny, nz) bool
    spacing : (3,) voxel size [mm] (sets the removal order: farthest from the mask first)
    fg26 : connectivity (26, 6) if True, else (6, 26)
    allowed : optional (nx, ny, nz) bool: background voxels outside it are removed first
        whatever their distance (they may still be kept when a tunnel has no plug inside it)
    band_mm : the thinning starts from the voxels within this distance of the mask when that
        set is a ball (one component, no cavity, Euler characteristic 1), else from the whole
        box (None: always the box).  On the sample build's cartilages the 4 mm band gives the
        box's plugs voxel for voxel in a third of the time.

    Returns
    -------
    (nx, ny, nz) bool: the mask plus the plug voxels (and cavities); one component if the
    mask is one component, genus 0.
    """
    from scipy import ndimage

    m = _check(mask)
    d = ndimage.distance_transform_edt(~m, sampling=np.asarray(spacing, float)).astype(np.float64)
    X = np.ones(m.shape, np.uint8)
    if band_mm is not None:
        X = (d <= band_mm).astype(np.uint8)
    X[0, :, :] = X[-1, :, :] = 0
    X[:, 0, :] = X[:, -1, :] = 0
    X[:, :, 0] = X[:, :, -1] = 0
    if band_mm is not None and not _is_ball(X.astype(bool), fg26):
        X[1:-1, 1:-1, 1:-1] = 1
    if allowed is not None:
        d = d + np.where(np.pad(np.asarray(allowed, bool), 1), 0.0, 1e6)
    _homotopic(X, ~m, d, fg26, True, _N26, _C26, _N6, _C6, _L1)
    return X[1:-1, 1:-1, 1:-1].astype(bool)


def _is_ball(X: np.ndarray, fg26: bool) -> bool:
    """One foreground component, one background component (no cavity; the border is
    background) and Euler characteristic 1 (no tunnel)."""
    from scipy import ndimage

    full, face = np.ones((3, 3, 3), bool), None
    if ndimage.label(X, structure=full if fg26 else face)[1] != 1:
        return False
    if ndimage.label(~X, structure=face if fg26 else full)[1] != 1:
        return False
    return euler_characteristic(X, fg26) == 1


def cut_handles(mask: np.ndarray, spacing=(1.0, 1.0, 1.0), fg26: bool = True) -> np.ndarray:
    """Largest-depth subset of ``mask`` of genus 0 (one component, no tunnel, no cavity):
    grown from the deepest voxel, adding the deepest simple mask voxels first.

    Returns (nx, ny, nz) bool, a subset of ``mask`` (the voxels left out cut the handles;
    with a mask of several components only the deepest voxel's component is grown)."""
    from scipy import ndimage

    m = _check(mask)
    d = ndimage.distance_transform_edt(m, sampling=np.asarray(spacing, float)).astype(np.float64)
    X = np.zeros(m.shape, np.uint8)
    X[np.unravel_index(int(np.argmax(d)), d.shape)] = 1
    _homotopic(X, m, d, fg26, False, _N26, _C26, _N6, _C6, _L1)
    return X[1:-1, 1:-1, 1:-1].astype(bool)


def euler_characteristic(mask: np.ndarray, fg26: bool = True) -> int:
    """Euler characteristic of a voxel set (components - tunnels + cavities).

    With ``fg26`` the set is the union of its closed unit cubes (26-connected foreground,
    V - E + F - C of the lattice cells it touches).  Otherwise (6-connected foreground) it is
    the open set left in a box K by the closed cubes Bc of the background; from
    chi(K) = chi(Bc) + chi_c(open set) and chi_c = -chi for an open 3-manifold,
    chi = chi(Bc) - 1."""
    m = np.pad(np.asarray(mask, bool), 1)
    if not fg26:
        return _euler_closed(~m) - 1
    return _euler_closed(m)


def _euler_closed(m: np.ndarray) -> int:
    """chi of the union of the closed unit cubes of m (V - E + F - C, lattice cells touched)."""
    p = np.pad(m.astype(bool), 1)
    C = int(p.sum())
    F = E = 0
    s = p.shape
    for a in range(3):
        lo = [slice(None)] * 3
        hi = [slice(None)] * 3
        lo[a], hi[a] = slice(0, s[a] - 1), slice(1, s[a])
        F += int(np.count_nonzero(p[tuple(lo)] | p[tuple(hi)]))
    for a in range(3):
        b, c = [x for x in range(3) if x != a]
        acc = None
        for db in (0, 1):
            for dc in (0, 1):
                sl = [slice(None)] * 3
                sl[b] = slice(db, s[b] - 1 + db)
                sl[c] = slice(dc, s[c] - 1 + dc)
                acc = p[tuple(sl)] if acc is None else acc | p[tuple(sl)]
        E += int(np.count_nonzero(acc))
    acc = None
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                q = p[dx:s[0] - 1 + dx, dy:s[1] - 1 + dy, dz:s[2] - 1 + dz]
                acc = q if acc is None else acc | q
    V = int(np.count_nonzero(acc))
    return V - E + F - C


def mask_genus(mask: np.ndarray, fg26: bool = True) -> int:
    """Genus (number of handles) of a mask with one component and no cavity:
    (2 - 2 chi) / 2 = 1 - chi."""
    return 1 - euler_characteristic(mask, fg26)

"""Topology repair of closed cartilage-plate targets: tunnels (handles) through the plate closed.

A label map's plate cartilage (tibial, patellar) can come out of marching cubes with tunnels
through its thickness (segmentation gaps): the closed surface then has genus > 0, while a real
cartilage plate is a disk-like solid (genus 0).  The hex template is genus 0, so the morph
either follows the tunnel walls with stretched elements or bridges them.
:func:`close_plate_tunnels` closes every tunnel that runs through the thickness:

1. the plate's frame: principal axes of the (area-weighted) surface, thickness = the smallest;
2. every grid column along the thickness axis (spacing ``voxel`` mm) is cast against the
   surface (exact ray / triangle hits): the columns with hits are the plate's footprint; the
   parity of the hits below each grid point gives inside / outside;
3. holes of the footprint are the tunnels (those with a footprint >= ``min_area`` mm^2 are
   plugged); each is widened by ``margin`` mm into the plate, and over it the plate's top and
   bottom heights are extended harmonically (discrete Laplace equation on the grid, the
   heights of the surrounding columns fixed): a plug between bottom + e and top - e, e =
   ``inset`` over the tunnel, diving to inset + 0.3 x the thickness at the widened region's
   edge so the plug's edge stays buried in the plate;
4. ``method="union"`` (default): the plug alone is meshed (marching cubes of its signed
   distance, decimated to the original's median triangle area) and united with the original
   surface by an exact mesh boolean (manifold3d, float64), so every original triangle away from
   the plugs is kept as it is (mm frame exact); ``method="resample"``: the union re-extracted
   as a whole by marching cubes of min(signed distances) (the original's exact in a band of
   1.75 voxels), every face resampled;
5. the result is checked to be closed and its genus computed again; handles left beyond the
   small tunnels left on purpose raise :class:`~kneeprep.errors.MeshError` when ``strict``.

Lengths mm, volumes mm^3, areas mm^2.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from numba import njit

from kneeprep.errors import MeshError

#: fraction of the margin over which a plug dives from the tunnel level into the plate
PLUG_DIVE = 1.0


def surface_genus(vertices: np.ndarray, faces: np.ndarray) -> int:
    """Total genus of a closed triangle surface: sum over its edge-connected pieces of
    (2 - Euler characteristic) / 2, a vertex where several face fans meet (a pinch) counted
    once per fan (as if the fans were pulled apart).

    Parameters
    ----------
    vertices : (n, 3) float
    faces : (m, 3) int

    Returns
    -------
    int
        Genus (0 for a sphere-like surface, 1 for a torus).

    Raises
    ------
    MeshError
        The surface is not closed and manifold along its edges (an edge not shared by exactly
        two faces).
    """
    import scipy.sparse.csgraph as cg
    f = np.asarray(faces, np.int64)
    m = len(f)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    ef = np.tile(np.arange(m), 3)
    key = np.sort(e, axis=1)
    order = np.lexsort((key[:, 1], key[:, 0]))
    key, ef = key[order], ef[order]
    u, start, cnt = np.unique(key, axis=0, return_index=True, return_counts=True)
    if (cnt != 2).any():
        raise MeshError(f"surface_genus: {int((cnt != 2).sum())} edge(s) not shared by exactly "
                        f"two faces (the surface is not closed and manifold)")
    fa, fb = ef[start], ef[start + 1]
    # corners (face, local vertex) joined across every edge at both of its ends: the groups
    # are the vertex fans
    def corner(face, vert):
        return 3 * face + np.argmax(f[face] == vert[:, None], axis=1)
    ca = np.r_[corner(fa, u[:, 0]), corner(fa, u[:, 1])]
    cb = np.r_[corner(fb, u[:, 0]), corner(fb, u[:, 1])]
    g = sp.coo_matrix((np.ones(len(ca)), (ca, cb)), shape=(3 * m, 3 * m))
    n_fans = cg.connected_components(g, directed=False)[0]
    gf = sp.coo_matrix((np.ones(len(fa)), (fa, fb)), shape=(m, m))
    n_pieces = cg.connected_components(gf, directed=False)[0]
    chi = n_fans - len(u) + m
    return int((2 * n_pieces - chi) // 2)


@njit(cache=True)
def _column_hits(v, f, ox, oy, oz, h, nx, ny, nz, flips, count, zlo, zhi):
    """Cast the grid columns (x, y) = (ox + h i, oy + h j) along +z against the triangles.
    flips[i, j, k] toggles for every hit between grid heights k-1 and k (so the cumulative parity
    along k is inside / outside); count, zlo, zhi = number of hits, lowest and highest hit z."""
    for t in range(f.shape[0]):
        a = v[f[t, 0]]; b = v[f[t, 1]]; c = v[f[t, 2]]
        x0 = min(a[0], b[0], c[0]); x1 = max(a[0], b[0], c[0])
        y0 = min(a[1], b[1], c[1]); y1 = max(a[1], b[1], c[1])
        i0 = max(0, int(np.ceil((x0 - ox) / h))); i1 = min(nx - 1, int(np.floor((x1 - ox) / h)))
        j0 = max(0, int(np.ceil((y0 - oy) / h))); j1 = min(ny - 1, int(np.floor((y1 - oy) / h)))
        det = (b[0] - a[0]) * (c[1] - a[1]) - (c[0] - a[0]) * (b[1] - a[1])
        if det == 0.0:
            continue
        for i in range(i0, i1 + 1):
            px = ox + h * i
            for j in range(j0, j1 + 1):
                py = oy + h * j
                l1 = ((b[0] - px) * (c[1] - py) - (c[0] - px) * (b[1] - py)) / det
                l2 = ((c[0] - px) * (a[1] - py) - (a[0] - px) * (c[1] - py)) / det
                l3 = 1.0 - l1 - l2
                if l1 < 0.0 or l2 < 0.0 or l3 < 0.0:
                    continue
                z = l1 * a[2] + l2 * b[2] + l3 * c[2]
                count[i, j] += 1
                if z < zlo[i, j]:
                    zlo[i, j] = z
                if z > zhi[i, j]:
                    zhi[i, j] = z
                k = int(np.ceil((z - oz) / h))
                if k < 0:
                    k = 0
                if k < nz:
                    flips[i, j, k] ^= 1


def _principal_frame(v, f):
    """Area-weighted centroid and rotation (columns: largest, middle, smallest principal axis;
    right-handed) of a surface."""
    tri = v[f]
    a = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    cen = tri.mean(1)
    c = (a[:, None] * cen).sum(0) / a.sum()
    d = cen - c
    C = (a[:, None, None] * d[:, :, None] * d[:, None, :]).sum(0)
    _, V = np.linalg.eigh(C)
    R = V[:, ::-1].copy()
    if np.linalg.det(R) < 0:
        R[:, 1] = -R[:, 1]
    return c, R


def _harmonic_fill(known_mask, values, unknown_mask):
    """Solve the 4-neighbour discrete Laplace equation on the unknown cells of a 2-D grid with
    the known cells' values fixed (cells that are neither: no flux).  Returns the filled grid
    (unknown cells with no known cell in their component stay NaN)."""
    from scipy.sparse.linalg import spsolve
    nx, ny = unknown_mask.shape
    idx = -np.ones((nx, ny), np.int64)
    ui, uj = np.nonzero(unknown_mask)
    idx[ui, uj] = np.arange(len(ui))
    rows, cols, diag = [], [], np.zeros(len(ui))
    rhs = np.zeros(len(ui)); nk = np.zeros(len(ui))
    for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1)):
        ni, nj = ui + di, uj + dj
        ok = (ni >= 0) & (ni < nx) & (nj >= 0) & (nj < ny)
        ni_c, nj_c = np.clip(ni, 0, nx - 1), np.clip(nj, 0, ny - 1)
        isu = ok & unknown_mask[ni_c, nj_c]
        isk = ok & known_mask[ni_c, nj_c] & ~isu
        diag += isu | isk
        rows.append(np.flatnonzero(isu)); cols.append(idx[ni_c[isu], nj_c[isu]])
        rhs[isk] += values[ni_c[isk], nj_c[isk]]; nk += isk
    rows = np.concatenate(rows); cols = np.concatenate(cols)
    A = sp.csr_matrix((np.r_[diag, -np.ones(len(rows))],
                       (np.r_[np.arange(len(ui)), rows], np.r_[np.arange(len(ui)), cols])),
                      shape=(len(ui),) * 2)
    out = np.where(known_mask, values, np.nan)
    if len(ui) == 0:
        return out
    # components without any known neighbour are singular: left NaN
    import scipy.sparse.csgraph as cg
    _, comp = cg.connected_components(A, directed=False)
    has_k = np.bincount(comp, weights=nk, minlength=comp.max() + 1) > 0
    good = has_k[comp]
    if good.any():
        gi = np.flatnonzero(good)
        Ag = A[gi][:, gi].tocsc()
        out[ui[gi], uj[gi]] = spsolve(Ag, rhs[gi])
    return out


@dataclass
class TunnelRepair:
    """Result of :func:`close_plate_tunnels`: the repaired closed surface (mm, input frame) and
    what the repair changed (``info``: genus before / after, tunnels closed with their footprint
    areas [mm^2], volume [mm^3] and area [mm^2] before / after, voxel size)."""
    vertices: np.ndarray
    faces: np.ndarray
    info: dict = field(default_factory=dict)
    original: object = None     # the input Surface (set by repair_plate_target)
    real_face: np.ndarray | None = None  # (m,) bool: repaired faces lying on the original


def close_plate_tunnels(vertices: np.ndarray, faces: np.ndarray, voxel: float = 0.3,
                        margin: float = 1.0, name: str = "target",
                        max_faces: int | None = None, method: str = "union",
                        inset: float = 0.05, strict: bool = True,
                        min_area: float = 0.0, bay_width: float = 0.0) -> TunnelRepair | None:
    """Close the tunnels through a closed plate-like surface (see the module docstring).

    Parameters
    ----------
    vertices : (n, 3) float, mm
    faces : (m, 3) int
        Closed, consistently oriented (outward) surface of one plate.
    voxel : float
        Grid spacing [mm] of the columns and of the signed-distance grid.
    margin : float
        How far [mm] the plug of a tunnel reaches past the tunnel's edge into full-thickness
        plate (the plug's top and bottom are extended from there).
    name : str
        Used in messages.
    max_faces : int or None
        ``resample`` only: decimate the extracted surface (quadric error, fast-simplification)
        to about this many faces; kept undecimated if the decimation changes the topology.
    method : {"union", "resample"}
        ``union``: the plugs are meshed alone (marching cubes of their signed distance) and
        joined to the original surface by an exact mesh boolean (manifold3d), so the original
        triangles stay where no plug is; ``resample``: the whole union re-extracted by marching
        cubes of min(signed distances) (every face resampled at ``voxel``).
    inset : float
        ``union``: the plugs' top and bottom lie this far [mm] inside the plate's extended top
        and bottom, so their faces cross the original surface instead of nearly touching it.

    min_area : float
        Tunnels whose footprint (cross-section along the thickness axis) is smaller than this
        [mm^2] are left open.
    bay_width : float
        Also fill the footprint's bays narrower than this [mm] (0 = none): the parts added by
        a 2-D morphological closing of the footprint with a disk of this diameter whose area
        is at least ``max(min_area, voxel^2)`` and that reach at least ``min(bay_width / 4, 1)`` mm from
        their own edge (not the slivers a closing adds along any concave outline) are plugged
        like tunnels (plate heights extended over them; the plug does not dive where it
        meets no plate, so its wall at the bay's mouth is full height).  A label map's crack
        or notch running into the plate from its rim (the pyMSKT / sample patellar cartilage:
        a 3-4 mm wide inferior notch) is thereby filled; a genus-0 target with such a bay is
        repaired too.
    strict : bool
        Raise MeshError when more handles are left after the repair than the tunnels left on
        purpose (under ``min_area``); else they are returned in ``info["genus_after"]`` (with
        no tunnel plugged the surface is returned unchanged).

    Returns
    -------
    TunnelRepair or None
        None when the surface is already genus 0 (nothing to repair).

    Raises
    ------
    MeshError
        The surface is not closed; a tunnel has no plate around it; or (``strict``) genus > 0
        is left after the repair (a handle that does not run through the plate's thickness).
    """
    from scipy import ndimage as ndi
    v = np.asarray(vertices, float); f = np.asarray(faces, np.int64)
    try:
        g0 = surface_genus(v, f)
    except MeshError as e:
        raise MeshError(f"{name}: cannot repair the target's topology: {e}") from e
    if g0 == 0 and bay_width <= 0:
        return None
    h = float(voxel)
    c, R = _principal_frame(v, f)
    Y = (v - c) @ R
    pad = 4
    lo = Y.min(0) - pad * h
    n = (np.ceil((Y.max(0) + pad * h - lo) / h).astype(np.int64) + 1)
    # column offsets irrational in h: no column runs exactly through a vertex or an edge
    o = lo + h * np.array([1e-3 * np.pi, 1e-3 * np.e, 0.0])
    flips = np.zeros(n, np.uint8)
    count = np.zeros(n[:2], np.int64)
    zlo = np.full(n[:2], np.inf); zhi = np.full(n[:2], -np.inf)
    _column_hits(np.ascontiguousarray(Y), np.ascontiguousarray(f), o[0], o[1], o[2], h,
                 int(n[0]), int(n[1]), int(n[2]), flips, count, zlo, zhi)
    if (count % 2).any():
        raise MeshError(f"{name}: cannot repair the target's topology: "
                        f"{int((count % 2).sum())} grid column(s) cross the surface an odd "
                        f"number of times (not closed)")
    inside = (np.cumsum(flips, axis=2) % 2).astype(bool)
    foot = count >= 2
    filled = ndi.binary_fill_holes(foot)
    holes = filled & ~foot
    lab, n_all = ndi.label(holes)
    area_all = np.bincount(lab.ravel(), minlength=n_all + 1)[1:] * h * h
    big = np.flatnonzero(area_all >= min_area) + 1   # smaller ones are left (the morph caps them)
    holes = np.isin(lab, big)
    n_holes = len(big)
    hole_area = [float(a) for a in area_all[big - 1]]
    small_area = [float(a) for a in area_all[area_all < min_area]]
    bays, bay_area = _footprint_bays(filled, h, bay_width, min_area)
    n_bays = len(bay_area)
    if n_bays:
        holes = holes | bays
        filled = filled | bays
    r = max(1, int(round(margin / h)))
    disk = np.add.outer(np.arange(-r, r + 1) ** 2, np.arange(-r, r + 1) ** 2) <= r * r
    U = ndi.binary_dilation(holes, disk) & filled if n_holes + n_bays else np.zeros_like(foot)
    K = foot & ~U
    zt = _harmonic_fill(K, np.where(foot, zhi, 0.0), U)
    zb = _harmonic_fill(K, np.where(foot, zlo, 0.0), U)
    if (np.isnan(zt[U]).any() or np.isnan(zb[U]).any()):
        raise MeshError(f"{name}: cannot repair the target's topology: a tunnel has no "
                        f"full-thickness plate around it")
    nf_mc = 0
    if n_holes + n_bays == 0:  # no tunnel through the thickness: nothing to plug
        if g0 == 0:
            return None
        Yn, mf = Y, f
    elif method == "union":
        Yn, mf = _union_plugs(Y, f, U, zt, zb, o, h, n, inset, margin,
                              plate=K if n_bays else None)
    elif method == "resample":
        Yn, mf = _resample_union(Y, f, inside, U, zt, zb, o, h, n, margin)
        nf_mc = len(mf)
        if max_faces is not None and len(mf) > max_faces:
            Yd, fd = _decimate(Yn, mf, max_faces)
            try:
                ok = surface_genus(Yd, fd) == 0 and _signed_volume(Yd, fd) > 0
            except MeshError:
                ok = False
            if ok:
                Yn, mf = Yd, fd
    else:
        raise ValueError(f"close_plate_tunnels: method must be 'union' or 'resample', "
                         f"got {method!r}")
    Xn = Yn @ R.T + c
    try:
        g1 = surface_genus(Xn, mf)
    except MeshError as e:
        raise MeshError(f"{name}: the repaired target is not a closed surface ({e})") from e
    if g1 > len(small_area) and strict:  # more handles than the small tunnels left on purpose
        raise MeshError(f"{name}: the target surface has genus {g0} (tunnels through the "
                        f"segmented structure); the repair closed {n_holes} tunnel(s) through "
                        f"the plate's thickness but genus {g1} is left ({len(small_area)} "
                        f"tunnel(s) under min_area {min_area} mm^2 left on purpose; the other(s): "
                        f"handles that do not run through the thickness, or narrower than the "
                        f"{h} mm columns); "
                        f"fix the segmentation, or set mesh.tunnel_strict: false (mesh it with "
                        f"the handle) or mesh.close_tunnels: false")
    vol0, vol1 = _signed_volume(v, f), _signed_volume(Xn, mf)
    info = dict(genus_before=int(g0), genus_after=int(g1), tunnels_closed=int(n_holes),
                tunnel_footprint_area_mm2=hole_area, tunnels_left_footprint_mm2=small_area,
                bays_closed=int(n_bays), bay_area_mm2=bay_area, bay_width_mm=float(bay_width),
                min_area_mm2=float(min_area), voxel_mm=h, margin_mm=float(margin),
                volume_before_mm3=vol0, volume_after_mm3=vol1,
                volume_added_mm3=vol1 - vol0, volume_added_fraction=vol1 / vol0 - 1,
                area_before_mm2=_area(v, f), area_after_mm2=_area(Xn, mf),
                faces_before=int(len(f)), faces_marching_cubes=int(nf_mc), method=method,
                faces_after=int(len(mf)))
    return TunnelRepair(Xn, mf, info)


def _footprint_bays(filled, h, bay_width, min_area):
    """(mask, areas mm^2) of the bays of a footprint (holes already filled) narrower than
    bay_width: components of its 2-D closing by a disk of that diameter, minus the footprint,
    with an area >= max(min_area, h^2) and reaching >= min(bay_width / 4, 1 mm) from their
    own edge."""
    from scipy import ndimage as ndi
    if bay_width <= 0:
        return np.zeros_like(filled), []
    rb = max(1, int(round(0.5 * bay_width / h)))
    dk = np.add.outer(np.arange(-rb, rb + 1) ** 2, np.arange(-rb, rb + 1) ** 2) <= rb * rb
    pad = rb + 1
    closed = ndi.binary_closing(np.pad(filled, pad), dk)[pad:-pad, pad:-pad] & ~filled
    lab, nb = ndi.label(closed)
    keep = np.zeros_like(filled); areas = []
    depth = ndi.distance_transform_edt(closed) * h
    for k, sl in enumerate(ndi.find_objects(lab), start=1):
        comp = lab[sl] == k
        a = float(comp.sum() * h * h)
        if a >= max(min_area, h * h) and depth[sl][comp].max() >= min(0.25 * bay_width, 1.0):
            keep[sl] |= comp; areas.append(a)
    return keep, areas


def _plug_sdf(U, zt, zb, o, h, n, inset, margin, plate=None):
    """Signed distance (approximate off the top / bottom: vertical and lateral distances) of
    the plugs over the grid columns U, between zb + e and zt - e: e = inset over the tunnel,
    growing to inset + 0.3 x the thickness at U's edge (over its outer margin / 2), so the
    plug's edge stays buried in the plate and only its middle fills the tunnel.  ``plate``
    (bool grid, optional): the dive is measured from the plate's columns only, so a plug
    that reaches past the plate (a bay's mouth) keeps its full height there."""
    from scipy import ndimage as ndi
    zk = o[2] + h * np.arange(n[2])
    din = (ndi.distance_transform_edt(U) if plate is None else
           np.where(U, ndi.distance_transform_edt(~plate), 0.0)) * h
    lat = np.where(U, -din, ndi.distance_transform_edt(~U) * h)
    rho = np.clip(din / max(PLUG_DIVE * margin, h), 0.0, 1.0)
    e = inset + 0.3 * np.where(U, zt - zb, 0.0) * (1.0 - rho)
    top = np.where(U, zt - e, 0.0)[:, :, None]; bot = np.where(U, zb + e, 0.0)[:, :, None]
    vert = np.maximum(zk[None, None, :] - top, bot - zk[None, None, :])
    return np.where(U[:, :, None], np.maximum(vert, lat[:, :, None]), lat[:, :, None])


def _marching(sdf, o, h):
    from skimage.measure import marching_cubes
    mv, mf, _, _ = marching_cubes(sdf, level=0.0, spacing=(h, h, h))
    mv, mf = _largest_piece(mv + o, np.asarray(mf, np.int64))
    if _signed_volume(mv, mf) < 0:
        mf = mf[:, ::-1].copy()
    return mv, mf


def _union_plugs(Y, f, U, zt, zb, o, h, n, inset, margin, plate=None):
    """Original surface united with the plugs by manifold3d's exact boolean (float64)."""
    tri_area = float(np.median(0.5 * np.linalg.norm(np.cross(Y[f[:, 1]] - Y[f[:, 0]],
                                                             Y[f[:, 2]] - Y[f[:, 0]]), axis=1)))
    import manifold3d as m3
    from scipy import ndimage as ndi
    lab, nl = ndi.label(U)
    out = m3.Manifold(m3.Mesh64(vert_properties=np.ascontiguousarray(Y, np.float64),
                                tri_verts=np.ascontiguousarray(f, np.uint64)))
    if out.status() != m3.Error.NoError:
        raise MeshError(f"manifold3d refused the target surface ({out.status()})")
    plugs = []
    for k, sl in enumerate(ndi.find_objects(lab), start=1):
        sl = tuple(slice(max(0, s.start - 3), s.stop + 3) for s in sl)
        Uk = np.zeros_like(U); Uk[sl] = (lab == k)[sl]
        sub = _plug_sdf(Uk[sl], zt[sl], zb[sl], o + h * np.array([sl[0].start, sl[1].start, 0]),
                        h, (sl[0].stop - sl[0].start, sl[1].stop - sl[1].start, n[2]), inset,
                        margin, plate=None if plate is None else plate[sl])
        sub = np.pad(sub, 1, constant_values=h)
        pv, pf = _marching(sub, o + h * np.array([sl[0].start - 1, sl[1].start - 1, -1]), h)
        # as coarse as the original's triangles: the morph's alignment and registration sample
        # the target's vertices, so a plug of dense marching-cubes vertices would bias them
        n_want = max(64, int(_area(pv, pf) / tri_area))
        if len(pf) > 1.5 * n_want:
            dv, df = _decimate(pv, pf, n_want)
            try:
                if surface_genus(dv, df) == 0 and _signed_volume(dv, df) > 0:
                    pv, pf = dv, df
            except MeshError:
                pass
        pm = m3.Manifold(m3.Mesh64(vert_properties=np.ascontiguousarray(pv, np.float64),
                                   tri_verts=np.ascontiguousarray(pf, np.uint64)))
        if pm.status() != m3.Error.NoError:
            raise MeshError(f"manifold3d refused plug {k} ({pm.status()})")
        plugs.append(pm)
    if plugs:
        out = m3.Manifold.batch_boolean([out] + plugs, m3.OpType.Add)
    mesh = out.to_mesh64()
    return (np.asarray(mesh.vert_properties, float)[:, :3].copy(),
            np.asarray(mesh.tri_verts, np.int64).copy())


def _resample_union(Y, f, inside, U, zt, zb, o, h, n, margin):
    """Union of the original and the plugs re-extracted by marching cubes: min of the signed
    distances, the original's exact (closest points) within 1.75 voxels of its surface."""
    from scipy import ndimage as ndi
    from kneeprep.geometry.morph import Surface
    d_in = ndi.distance_transform_edt(inside) * h
    d_out = ndi.distance_transform_edt(~inside) * h
    sdf = np.where(inside, -d_in, d_out)
    band = d_in + d_out <= 1.75 * h  # one of the two is 0; MC needs |sdf| <= sqrt(3) h
    _, dist, _ = Surface(Y, f).closest(o + h * np.argwhere(band), exact=True)
    sdf[band] = np.where(inside[band], -dist, dist)
    sdf[~band] = np.where(inside[~band], np.minimum(sdf[~band], -1.75 * h),
                          np.maximum(sdf[~band], 1.75 * h))
    if U.any():
        sdf = np.minimum(sdf, _plug_sdf(U, zt, zb, o, h, n, 0.0, margin))
    return _marching(sdf, o, h)


def _signed_volume(v, f) -> float:
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def _area(v, f) -> float:
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    return float(0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1).sum())


def _largest_piece(v, f):
    """The edge-connected piece with the most faces, vertices renumbered."""
    import scipy.sparse.csgraph as cg
    nv = len(v)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    g = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(nv, nv))
    _, lab = cg.connected_components(g, directed=False)
    fl = lab[f[:, 0]]
    keep = f[fl == np.bincount(fl).argmax()]
    used, inv = np.unique(keep, return_inverse=True)
    return v[used], inv.reshape(-1, 3)


def _decimate(v, f, max_faces):
    import fast_simplification
    red = 1.0 - max_faces / len(f)
    vd, fd = fast_simplification.simplify(np.asarray(v, np.float32), np.asarray(f, np.int32),
                                          target_reduction=red)
    return np.asarray(vd, float), np.asarray(fd, np.int64)


def repair_plate_target(tgt, name: str, params, warnings: list):
    """Hook of the morph for a closed plate target: close its tunnels when it has any.

    Parameters
    ----------
    tgt : kneeprep.geometry.morph.Surface
        Closed, outward-oriented target (mm).
    name : str
    params : MeshParams
        ``tunnel_voxel``, ``tunnel_margin``.
    warnings : list of str
        The report's warnings; one is added when the target is repaired.

    Returns
    -------
    (Surface, TunnelRepair or None)
        The target to mesh (the repaired one, or ``tgt`` unchanged) and the repair; the
        repair's ``original`` attribute holds the input surface.
    """
    from kneeprep.geometry.morph import Surface
    try:
        rep = close_plate_tunnels(tgt.v, tgt.f, voxel=params.tunnel_voxel,
                                  margin=params.tunnel_margin, name=name,
                                  strict=params.tunnel_strict,
                                  min_area=params.tunnel_min_area,
                                  bay_width=params.tunnel_bay_width)
    except MeshError:
        raise
    except Exception as e:  # noqa: BLE001 - a library failure of the repair, named
        raise MeshError(f"{name}: the tunnel repair of the target failed ({e}); set "
                        f"mesh.close_tunnels: false to mesh it as it is") from e
    if rep is None:
        return tgt, None
    i = rep.info
    left = (f"; genus {i['genus_after']} is left (tunnels of footprint under "
            f"{i['min_area_mm2']} mm^2: {len(i['tunnels_left_footprint_mm2'])}, or handles that "
            f"do not run through the plate's thickness or are narrower than the "
            f"{i['voxel_mm']} mm columns), meshed as it is" if i["genus_after"] else "")
    if i["tunnels_closed"] + i["bays_closed"] == 0:
        warnings.append(f"{name}: the target surface has genus {i['genus_before']} but no "
                        f"tunnel through the plate's thickness was found{left}")
        return tgt, None
    new = Surface(rep.vertices, rep.faces)
    rep.original = tgt
    # faces of the repaired surface lying on the original (kept triangles or pieces of them)
    d = tgt.closest(new.centroid, exact=True)[1]
    rep.real_face = d < 1e-5
    pf = new.f[~rep.real_face]
    i["area_plugged_mm2"] = float(0.5 * np.linalg.norm(np.cross(
        new.v[pf[:, 1]] - new.v[pf[:, 0]], new.v[pf[:, 2]] - new.v[pf[:, 0]]), axis=1).sum())
    warnings.append(
        f"{name}: the target surface has genus {i['genus_before']} (tunnels through the "
        f"segmented plate); closed {i['tunnels_closed']} tunnel(s) of footprint "
        + ", ".join(f"{a:.1f}" for a in i["tunnel_footprint_area_mm2"])
        + (f" mm^2 and filled {i['bays_closed']} bay(s) of the rim narrower than "
           f"{i['bay_width_mm']} mm (" + ", ".join(f"{a:.1f}" for a in i["bay_area_mm2"])
           + ")" if i["bays_closed"] else "")
        + f" mm^2: volume {i['volume_added_mm3']:+.1f} mm^3 "
        f"({100 * i['volume_added_fraction']:+.1f} %), plug faces {i['area_plugged_mm2']:.1f} "
        f"mm^2{left}; the mesh is made and checked against the repaired target, "
        f"'target_repair' in the report gives its figures against the original surface")
    return new, rep


def against_original(X, bquads, rep: TunnelRepair, repaired, vol_mesh: float, params) -> dict:
    """Figures of a mesh made on a repaired target, measured against the ORIGINAL surface.

    Parameters
    ----------
    X : (n, 3) float
        Mesh nodes (mm).
    bquads : (k, 4) int
        Boundary quads of the mesh.
    rep : TunnelRepair
        From :func:`repair_plate_target` (has ``original`` and ``real_face``).
    repaired : Surface
        The repaired target the mesh was made on.
    vol_mesh : float
        Mesh volume [mm^3].
    params : MeshParams
        The distance and volume targets.

    Returns
    -------
    dict
        ``mesh_to_original`` (all boundary samples: 3 x 3 per quad), ``mesh_to_original_real``
        (samples whose closest repaired-target point is on the original surface, i.e. not on
        a plug), ``original_to_mesh`` (original vertices to the mesh boundary), each
        {mean, p99, max} mm; ``fraction_samples_on_plugs``; ``volume_error_original``;
        ``checks_against_original`` (mean / max distance on the real samples, volume);
        ``volume_split_mm3`` (:func:`volume_split`: the plug volume the mesh holds, the
        volume it misses / adds in the rim band and in all).
    """
    from kneeprep.geometry.morph import Surface, _quad_samples, _quads_to_tris
    s = _quad_samples(X, bquads)
    d_all = rep.original.closest(s, exact=True)[1]
    fi = repaired.closest(s, exact=True)[2]
    real = rep.real_face[fi]
    V, F = _quads_to_tris(X, bquads)
    d_back = Surface(V, F).closest(rep.original.v, exact=True)[1]
    st = lambda d: dict(mean=float(d.mean()), p99=float(np.quantile(d, 0.99)),  # noqa: E731
                        max=float(d.max())) if len(d) else None
    vol0 = rep.info["volume_before_mm3"]
    out = dict(mesh_to_original=st(d_all), mesh_to_original_real=st(d_all[real]),
               original_to_mesh=st(d_back), fraction_samples_on_plugs=float(1 - real.mean()),
               volume_error_original=vol_mesh / vol0 - 1)
    dr = out["mesh_to_original_real"]
    out["checks_against_original"] = dict(
        mean_distance=bool(dr is not None and dr["mean"] <= params.max_mean_distance),
        max_distance=bool(dr is not None and dr["max"] <= params.max_max_distance),
        volume=bool(abs(out["volume_error_original"]) <= params.max_volume_error))
    # where the volume differs: plugs held by the mesh or not, rim band, elsewhere
    out["volume_split_mm3"] = volume_split(V, F, rep)
    return out


def _inside_grid(Y, f, o, h, n, even_columns_only: bool = False):
    """(n0, n1, n2) bool: grid points o + h (i, j, k) inside the closed surface (Y, f) (frame of
    the grid), by the parity of exact column hits below each point.  even_columns_only: a column
    with an odd number of hits (the surface not closed there) is left outside."""
    flips = np.zeros(n, np.uint8)
    count = np.zeros(n[:2], np.int64)
    zlo = np.full(n[:2], np.inf); zhi = np.full(n[:2], -np.inf)
    _column_hits(np.ascontiguousarray(Y, float), np.ascontiguousarray(f, np.int64), o[0], o[1],
                 o[2], h, int(n[0]), int(n[1]), int(n[2]), flips, count, zlo, zhi)
    inside = np.bitwise_xor.accumulate(flips, axis=2).astype(bool)
    if even_columns_only:
        inside[count % 2 == 1] = False
    return inside


def volume_split(mesh_v: np.ndarray, mesh_f: np.ndarray, rep: TunnelRepair, voxel: float = 0.2,
                 rim_band: float = 3.0) -> dict:
    """Where the volume of a mesh made on a repaired target differs from that target: in the
    plugs, near the plate's rim, or elsewhere.

    The original, the repaired target and the mesh's boundary (closed triangle surface) are
    sampled on one grid in the original's principal frame (``voxel`` mm, inside = parity of
    exact column hits), so every figure is a voxel count x voxel^3 (error of the order of
    area x voxel / 2 for each surface).

    Parameters
    ----------
    mesh_v : (n, 3) float
        Vertices of the mesh's closed boundary surface (mm, target frame).
    mesh_f : (m, 3) int
        Its triangles (e.g. the boundary quads split in two).
    rep : TunnelRepair
        With ``original`` (Surface) set (:func:`repair_plate_target`); ``rep.vertices`` /
        ``rep.faces`` the repaired target.
    voxel : float
        Grid spacing [mm].
    rim_band : float
        Columns within this distance [mm] (in the plate's plane) of the repaired target's
        footprint outline count as the rim band.

    Returns
    -------
    dict
        mm^3: ``plug`` (repaired minus original), ``plug_in_mesh``, ``missed`` (repaired, not
        in the mesh), ``extra`` (mesh, not in the repaired target), ``missed_rim`` /
        ``extra_rim`` (the same within the rim band), ``missed_plug`` (plug not in the mesh);
        ``repaired`` and ``mesh`` volumes; ``voxel_mm``, ``rim_band_mm``.
    """
    from scipy import ndimage as ndi
    h = float(voxel)
    if h <= 0 or rim_band < 0:
        raise ValueError(f"volume_split: voxel must be > 0 and rim_band >= 0, got {voxel}, "
                         f"{rim_band}")
    ov, of = rep.original.v, rep.original.f
    c, R = _principal_frame(ov, of)
    Ys = [(np.asarray(a, float) - c) @ R for a in (ov, rep.vertices, mesh_v)]
    lo = np.min([y.min(0) for y in Ys], axis=0) - 2 * h
    hi = np.max([y.max(0) for y in Ys], axis=0) + 2 * h
    n = np.ceil((hi - lo) / h).astype(np.int64) + 1
    o = lo + h * np.array([1e-3 * np.pi, 1e-3 * np.e, 1e-3 * np.sqrt(2)])
    I0, I1, IM = (_inside_grid(y, ff, o, h, n)
                  for y, ff in zip(Ys, (of, rep.faces, mesh_f)))
    dv = h ** 3
    foot = I1.any(2)
    rim = (ndi.distance_transform_edt(foot) * h <= rim_band)[:, :, None]
    plug = I1 & ~I0
    miss, extra = I1 & ~IM, IM & ~I1
    vol = lambda a: float(a.sum() * dv)  # noqa: E731
    return dict(repaired=vol(I1), mesh=vol(IM), plug=vol(plug), plug_in_mesh=vol(plug & IM),
                missed_plug=vol(plug & ~IM), missed=vol(miss), extra=vol(extra),
                missed_rim=vol(miss & rim), extra_rim=vol(extra & rim), voxel_mm=h,
                rim_band_mm=float(rim_band))

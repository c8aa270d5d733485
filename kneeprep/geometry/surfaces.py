"""Label maps -> triangulated surfaces in the specimen frame (mm), surface reports,
surface distances and surface file I/O.

The specimen frame is the physical frame of the label image (ITK LPS, mm).  A
voxel index (i, j, k) (ITK order: i fastest) maps to the physical point
``origin + D @ (spacing * (i, j, k))`` with ``D`` the direction-cosine matrix.

Pipeline of :func:`label_to_surface`: binary mask of one label cropped with
padding (so a structure cut by the field of view still gets a closed surface) ->
(optional) largest 26-connected component and cavity filling -> light Gaussian
blur of the binary (sub-sampled on grids finer than ``max_grid_mm``) -> marching
cubes (scikit-image) at the iso-level where the Taubin-smoothed surface keeps the
binary's volume -> index-to-physical map -> quadric decimation to a target edge
length (fast-simplification) -> repair (trimesh) -> volume restoration by a
uniform normal offset -> outward orientation.
"""
from __future__ import annotations

import math
import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import Mapping

import numpy as np

from kneeprep.errors import ImageError, MeshError
from kneeprep.model.model import TriSurface

__all__ = ["label_to_surface", "voxel_boundary_surface", "surface_report", "surface_distance",
           "read_surface", "write_surface", "run_surfaces", "taubin_smooth",
           "mesh_volume", "mesh_area", "is_watertight", "folded_edges", "euler_components"]

SURFACE_SUFFIXES = (".stl", ".vtp", ".ply", ".obj", ".vtk")


# ----------------------------------------------------------------- basic geometry

def mesh_area(v: np.ndarray, f: np.ndarray) -> float:
    """Total area [mm^2] of triangles f (m, 3) on vertices v (n, 3)."""
    return float(0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]],
                                               v[f[:, 2]] - v[f[:, 0]]), axis=1).sum())


def mesh_volume(v: np.ndarray, f: np.ndarray) -> float:
    """Signed enclosed volume [mm^3] (divergence theorem; > 0 for outward faces)."""
    return float(np.einsum("ij,ij->i", v[f[:, 0]], np.cross(v[f[:, 1]], v[f[:, 2]])).sum() / 6.0)


def _edges(f: np.ndarray) -> np.ndarray:
    """All directed half-edges (3m, 2) of faces f (m, 3)."""
    return np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])


def _unique_edges(f: np.ndarray) -> np.ndarray:
    """Undirected edges (k, 2), each once, lower index first (sorted keys; much
    faster than ``np.unique`` on millions of edges)."""
    e = np.sort(_edges(np.asarray(f, dtype=np.int64)), axis=1)
    n = int(e.max()) + 1 if len(e) else 1
    key = e[:, 0] * n + e[:, 1]
    key.sort()
    if len(key):
        key = key[np.r_[True, key[1:] != key[:-1]]]
    return np.stack([key // n, key % n], axis=1)


def euler_components(f: np.ndarray) -> tuple[int, int, int]:
    """(Euler characteristic V - E + F, connected components, vertices used) of the
    triangulated surface with faces f (m, 3); only vertices used by a face count, and two faces
    are connected when they share a vertex (edge graph)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    f = np.asarray(f, np.int64)
    e = _unique_edges(f)
    used = np.unique(f)
    n = int(f.max()) + 1
    g = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    lab = connected_components(g, directed=False)[1]
    return int(len(used) - len(e) + len(f)), int(len(np.unique(lab[used]))), int(len(used))


def mean_edge_length(v: np.ndarray, f: np.ndarray) -> float:
    """Mean length [mm] of the undirected edges of faces f (m, 3) on v (n, 3)."""
    e = _unique_edges(f)
    return float(np.linalg.norm(v[e[:, 1]] - v[e[:, 0]], axis=1).mean())


def _mean_halfedge_length(v: np.ndarray, f: np.ndarray) -> float:
    """Mean length over the half-edges (equals :func:`mean_edge_length` on a closed
    manifold, where every edge has two half-edges); no sorting."""
    d = np.concatenate([v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 1]],
                        v[f[:, 0]] - v[f[:, 2]]])
    return float(np.sqrt(np.einsum("ij,ij->i", d, d)).mean())


def is_watertight(f: np.ndarray) -> bool:
    """Every edge shared by exactly two faces, with opposite directions (closed,
    manifold at edges, consistently oriented)."""
    if len(f) == 0:
        return False
    e = _edges(np.asarray(f, dtype=np.int64))
    n = int(e.max()) + 1
    key = np.minimum(e[:, 0], e[:, 1]) * n + np.maximum(e[:, 0], e[:, 1])
    uniq, inv, cnt = np.unique(key, return_inverse=True, return_counts=True)
    if np.any(cnt != 2):
        return False
    forward = (e[:, 0] < e[:, 1]).astype(np.int64)
    # the two uses of each edge must run in opposite directions
    s = np.bincount(inv.ravel(), weights=forward, minlength=len(uniq))
    return bool(np.all(s == 1))


def folded_edges(v: np.ndarray, f: np.ndarray, max_angle_deg: float = 120.0) -> int:
    """Number of interior edges whose two faces' normals differ by more than
    ``max_angle_deg`` (folds, spikes or self-overlap of a consistently oriented
    surface)."""
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    fn = fn / np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-300)
    e = np.sort(_edges(np.asarray(f, dtype=np.int64)), axis=1)
    n = int(e.max()) + 1
    key = e[:, 0] * n + e[:, 1]
    order = np.argsort(key, kind="stable")
    k = key[order]
    pair = np.flatnonzero(k[1:] == k[:-1])  # consecutive equal keys: the two faces of an edge
    fa = order[pair] % len(f)
    fb = order[pair + 1] % len(f)
    cos = np.einsum("ij,ij->i", fn[fa], fn[fb])
    return int(np.count_nonzero(cos < math.cos(math.radians(max_angle_deg))))


def _vertex_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # area weighted
    vn = np.zeros_like(v)
    for k in range(3):
        np.add.at(vn, f[:, k], fn)
    return vn / np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-300)


# ------------------------------------------------------------------ image helpers

def _index_to_physical(img) -> tuple[np.ndarray, np.ndarray]:
    """(A, o) with physical = o + A @ index, A = D @ diag(spacing)."""
    d = np.asarray(img.GetDirection(), dtype=float).reshape(3, 3)
    s = np.asarray(img.GetSpacing(), dtype=float)
    return d * s[None, :], np.asarray(img.GetOrigin(), dtype=float)


def _label_crop(label_img, label_value: int, pad) -> tuple[np.ndarray, np.ndarray] | None:
    """Boolean mask of one label cropped to its bounding box grown by ``pad`` zero
    voxels per axis (int or (3,) in ITK order), in ITK index order (i, j, k), and
    the full-image index of its first voxel (may be negative); None if empty.

    Only the bounding box is transposed and copied (the full image is compared
    once), which matters for 512 x 512 x 200 images."""
    import SimpleITK as sitk

    if label_img.GetDimension() != 3 or label_img.GetNumberOfComponentsPerPixel() != 1:
        raise ImageError(f"label image must be a 3-D scalar image, got dimension "
                         f"{label_img.GetDimension()} with "
                         f"{label_img.GetNumberOfComponentsPerPixel()} components")
    a = sitk.GetArrayViewFromImage(label_img)  # (k, j, i)
    m = a == label_value
    lo, hi = [], []
    for ax in range(3):  # array axes k, j, i
        hit = np.flatnonzero(m.any(axis=tuple(b for b in range(3) if b != ax)))
        if len(hit) == 0:
            return None
        lo.append(int(hit[0]))
        hi.append(int(hit[-1]) + 1)
    pad = np.broadcast_to(np.asarray(pad, dtype=int), (3,))  # ITK order (i, j, k)
    lo_i, hi_i = np.array(lo[::-1]), np.array(hi[::-1])
    sub = np.zeros(tuple(hi_i - lo_i + 2 * pad), dtype=bool)
    box = m[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]].transpose(2, 1, 0)
    sub[tuple(slice(q, q + h - l) for q, l, h in zip(pad, lo_i, hi_i))] = box
    return sub, lo_i - pad


def _clean_mask(mask: np.ndarray, largest: bool, fill: bool) -> np.ndarray:
    """Largest 26-connected component and/or cavity filling of a mask whose border
    voxels are empty (a cropped, padded mask)."""
    from scipy import ndimage

    if largest:
        lab, n = ndimage.label(mask, structure=np.ones((3, 3, 3), bool))
        if n > 1:
            sizes = np.bincount(lab.ravel())
            sizes[0] = 0
            mask = lab == int(np.argmax(sizes))
    if fill:
        # cavities = background not 6-connected to the outside; the padded corner
        # voxel is outside.  One labelling pass instead of binary_fill_holes'
        # iterated dilations (same result for the default 6-connected background).
        bg, _ = ndimage.label(~mask)
        mask = bg != bg[0, 0, 0]
    return mask


def _blurred_field(sub: np.ndarray, sigma: float, step) -> np.ndarray:
    """Float32 field of the binary ``sub`` blurred by a Gaussian of ``sigma`` meshing
    voxels and sampled every ``step[a]``-th voxel along axis a (the blur of sigma *
    step fine voxels is the anti-alias filter of the sub-sampling)."""
    from scipy import ndimage

    step = np.broadcast_to(np.asarray(step, dtype=int), (3,))
    field = sub.astype(np.float32)
    if sigma > 0:
        field = ndimage.gaussian_filter(field, sigma=tuple(float(sigma * s) for s in step),
                                        mode="constant")
    if np.any(step > 1):
        field = np.ascontiguousarray(field[::step[0], ::step[1], ::step[2]])
    return field


def _mc_field(field: np.ndarray, level: float, offset: np.ndarray, step, A: np.ndarray,
              o: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Marching cubes of ``field`` at ``level``; sample (a, b, c) of the field is
    full-image index ``offset + step * (a, b, c)``.  Physical vertices, outward faces."""
    from skimage.measure import marching_cubes

    verts, faces, _, _ = marching_cubes(field, level=level, method="lewiner",
                                        allow_degenerate=False)
    step = np.broadcast_to(np.asarray(step, dtype=float), (3,))
    verts = verts * step[None, :] + np.asarray(offset, dtype=float)[None, :]
    v = o[None, :] + verts @ A.T
    f = faces.astype(np.int64)
    if mesh_volume(v, f) < 0:  # a reflecting direction matrix flips the winding
        f = f[:, ::-1].copy()
    return v, f


def _marching_cubes(sub: np.ndarray, offset: np.ndarray, A: np.ndarray, o: np.ndarray,
                    sigma: float, step=1) -> tuple[np.ndarray, np.ndarray]:
    """Marching cubes at 0.5 on the (blurred, sub-sampled) cropped binary ``sub``
    whose first voxel has full-image index ``offset``; returns physical vertices and
    faces oriented outward.  ``sub`` must have >= (2 + 4 sigma) * step empty voxels
    on each side."""
    field = _blurred_field(sub, sigma, step)
    if field.max() <= 0.5:
        raise MeshError("the structure is too thin to survive the Gaussian presmoothing "
                        f"(sigma {sigma} voxels); lower presmooth_sigma_vox")
    return _mc_field(field, 0.5, offset, step, A, o)


def _pad_for(sigma: float) -> int:
    return 2 + int(math.ceil(4 * sigma))


def _mc_step(spacing: np.ndarray, max_grid_mm: float | None) -> np.ndarray:
    """Per-axis sampling step (ITK order): axes finer than ``max_grid_mm`` are sampled
    every floor(max_grid_mm / spacing)-th voxel."""
    sp = np.asarray(spacing, dtype=float)
    if max_grid_mm is None:
        return np.ones(3, dtype=int)
    return np.maximum(1, np.floor(max_grid_mm / sp + 1e-9)).astype(int)


def _volume_matched_mc(field, offset, step, A, o, target: float, sigma: float, smooth,
                       bounds=(0.3, 0.7), tol: float = 0.002, max_iter: int = 4):
    """Marching cubes of the blurred field at the level in ``bounds`` for which the
    smoothed surface ``smooth(v, f)`` encloses ``target`` [mm^3] (the unsmoothed
    binary's volume).

    The Gaussian presmoothing removes volume from thin and noisy parts (a
    protruding voxel or a 1-2 voxel sheet loses part of its 0.5 level set) and
    Taubin smoothing of small, strongly curved shapes adds some; moving the level
    compensates both.  The enclosed volume falls monotonically with the level;
    secant steps on it, starting at 0.5 (where nearly every thick structure already
    meets ``tol``, so this costs nothing there).

    Returns (v, f, level, change_at_half): smoothed vertices, faces, the level and
    the relative volume change of the smoothed surface at level 0.5."""
    lo_l, hi_l = bounds
    level = 0.5
    v0, f = _mc_field(field, level, offset, step, A, o)
    v = smooth(v0, f)
    vol = mesh_volume(v, f)
    change_at_half = vol / target - 1.0
    prev = None
    for _ in range(max_iter):
        if abs(vol / target - 1) <= tol:
            break
        if prev is None:  # d(distance)/d(level) of a blurred step edge ~ sqrt(2 pi) sigma
            h = float(np.mean(np.linalg.norm(A, axis=0) * np.asarray(step)))  # mm per sample
            slope = -mesh_area(v, f) * math.sqrt(2 * math.pi) * max(sigma, 0.3) * h
        else:
            slope = (vol - prev[1]) / (level - prev[0])
            if not slope < 0:
                break
        new = float(np.clip(level + (target - vol) / slope, lo_l, hi_l))
        if new == level:
            break
        prev = (level, vol)
        level = new
        v0, f = _mc_field(field, level, offset, step, A, o)
        v = smooth(v0, f)
        vol = mesh_volume(v, f)
    return v, f, level, change_at_half


# -------------------------------------------------------------------- mesh steps

def taubin_smooth(v: np.ndarray, f: np.ndarray, iterations: int = 10, lam: float = 0.5,
                  mu: float = -0.53) -> np.ndarray:
    """Taubin lambda/mu smoothing with uniform (umbrella) weights (Taubin 1995,
    "A signal processing approach to fair surface design", SIGGRAPH).

    v (n, 3) mm, f (m, 3) -> smoothed (n, 3).  Low-pass without the shrinkage of
    plain Laplacian smoothing."""
    import scipy.sparse as sp

    if iterations <= 0:
        return v.copy()
    e = _edges(np.asarray(f, dtype=np.int64))
    n = len(v)
    # symmetric adjacency from the half-edges; duplicates are summed, then set to 1
    W = sp.csr_matrix((np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])),
                      shape=(n, n))
    W.sum_duplicates()
    W.data[:] = 1.0
    deg = np.diff(W.indptr).astype(float)
    P = (sp.diags(1.0 / np.maximum(deg, 1.0)) @ W).tocsr()  # neighbour average
    x = np.array(v, dtype=float, order="C")
    for _ in range(iterations):
        x += lam * (P @ x - x)
        x += mu * (P @ x - x)
    return x


def _decimate(v, f, target_edge: float | None):
    """Quadric decimation towards a mean edge length ``target_edge`` [mm].

    fast-simplification first (fast); its collapses occasionally glue two close
    sheets along an edge (a non-manifold edge).  Then milder reductions (1.1, 1.25 x
    the faces), VTK's vtkQuadricDecimation (volume preserving, slower), 1.5 x, VTK at
    1.25 x; if every try fails the undecimated mesh is kept (RuntimeWarning).
    """
    if target_edge is None:
        return v, f
    cur = _mean_halfedge_length(v, f)
    if cur >= target_edge:
        return v, f
    keep = (cur / target_edge) ** 2
    if len(f) * keep < 100:  # never decimate a small surface to nothing
        keep = min(1.0, 100 / len(f))
    if keep >= 0.98:
        return v, f
    import warnings

    def fast(k):
        import fast_simplification

        return fast_simplification.simplify(v.astype(np.float64), f.astype(np.int64),
                                            target_reduction=1.0 - k)

    def vtk_quadric(k):
        import pyvista as pv

        pd = pv.PolyData(v, np.hstack([np.full((len(f), 1), 3), f]).ravel())
        out = pd.decimate(1.0 - k, volume_preservation=True)
        return np.asarray(out.points), np.asarray(out.faces).reshape(-1, 4)[:, 1:]

    # milder fast reductions before the (10-20 x slower) VTK decimation
    for method, factor in ((fast, 1.0), (fast, 1.1), (fast, 1.25), (vtk_quadric, 1.0),
                           (fast, 1.5), (vtk_quadric, 1.25)):
        k = keep * factor
        if k >= 0.98:
            break
        v2, f2 = method(k)
        v2, f2 = _repair(np.asarray(v2, dtype=float), np.asarray(f2, dtype=np.int64))
        if is_watertight(f2):
            return v2, f2
    warnings.warn("decimation could not keep the surface manifold; kept the full-resolution "
                  "surface", RuntimeWarning, stacklevel=3)
    return v, f


def _repair(v, f):
    """Merge duplicates, drop degenerate faces, fix winding, fill small holes, drop
    unreferenced vertices.  Returns (v, f)."""
    import trimesh

    m = trimesh.Trimesh(v, f, process=True, validate=True)
    if not m.is_watertight or not m.is_winding_consistent:
        trimesh.repair.fix_winding(m)
        trimesh.repair.fill_holes(m)
        m.remove_unreferenced_vertices()
    if m.is_watertight and m.volume < 0:
        m.invert()
    return np.asarray(m.vertices, dtype=float), np.asarray(m.faces, dtype=np.int64)


def _restore_volume(v, f, target: float) -> np.ndarray:
    """Offset all vertices along their normals by (target - V) / A (first order)."""
    for _ in range(2):
        V, A = mesh_volume(v, f), mesh_area(v, f)
        if A <= 0:
            break
        v = v + ((target - V) / A) * _vertex_normals(v, f)
    return v


# ------------------------------------------------------------------- public API

def voxel_boundary_surface(label_img, label_value: int) -> TriSurface:
    """The voxel boundary of one label: marching cubes at 0.5 on the unsmoothed
    binary (no component filtering), in physical mm, outward faces.  The
    reference for :func:`surface_report`'s distance figures."""
    crop = _label_crop(label_img, label_value, _pad_for(0.0))
    if crop is None:
        raise MeshError(f"label {label_value}: no voxels")
    A, o = _index_to_physical(label_img)
    v, f = _marching_cubes(crop[0], crop[1], A, o, 0.0)
    return TriSurface(v, f)


def label_to_surface(label_img, label_value: int, params=None, name: str | None = None
                     ) -> TriSurface:
    """Triangulated, smoothed, decimated, watertight surface of one label.

    Parameters
    ----------
    label_img : SimpleITK.Image, 3-D integer label map (spacing, origin and
        direction cosines are honoured)
    label_value : the label to mesh
    params : kneeprep.geometry.params.SurfaceParams (defaults if None)
    name : structure name used in error messages

    Returns
    -------
    TriSurface : vertices (n, 3) mm in the image's physical frame, faces (m, 3)
        counter-clockwise seen from outside (outward normals).

    Raises
    ------
    MeshError if the label has no voxels, the surface cannot be closed, or
    smoothing and decimation change the enclosed volume by more than
    ``params.max_volume_change`` (before the final volume restoration).
    """
    return _label_to_surface(label_img, label_value, params, name)[0]


def _label_to_surface(label_img, label_value, params, name):
    """label_to_surface plus a dict of diagnostics."""
    from kneeprep.geometry.params import SurfaceParams

    p = params if params is not None else SurfaceParams()
    what = f"structure {name!r} (label {label_value})" if name else f"label {label_value}"
    step = _mc_step(label_img.GetSpacing(), p.max_grid_mm)
    crop = _label_crop(label_img, label_value, _pad_for(p.presmooth_sigma_vox) * step)
    if crop is None:
        raise MeshError(f"{what}: the label map has no voxels with this label")
    sub, off = crop
    A, o = _index_to_physical(label_img)
    n_vox = int(np.count_nonzero(sub))
    sub = _clean_mask(sub, p.keep_largest_component, p.fill_holes)
    surf, info = _extract(sub, off, A, o, step, p, what, n_vox)
    if p.topology_repair != "none":
        from kneeprep.geometry.label_topology import repair_label_topology

        surf, info = repair_label_topology(
            sub, surf, info, label_img.GetSpacing(), p,
            lambda m: _extract(m, off, A, o, step, p, what, n_vox),
            others=_other_labels(label_img, label_value, off, sub.shape), what=what)
    return surf, info


def _other_labels(label_img, label_value, off, shape) -> np.ndarray:
    """Boolean (shape, ITK order) crop starting at full-image index ``off`` (may reach past
    the image, padded with 0): voxels with a label other than 0 and ``label_value``."""
    import SimpleITK as sitk

    a = sitk.GetArrayViewFromImage(label_img)  # (k, j, i)
    size = np.array(a.shape[::-1])
    lo = np.maximum(off, 0)
    hi = np.minimum(np.asarray(off) + np.asarray(shape), size)
    out = np.zeros(shape, bool)
    if np.all(hi > lo):
        box = a[lo[2]:hi[2], lo[1]:hi[1], lo[0]:hi[0]].transpose(2, 1, 0)
        out[tuple(slice(l - q, h - q) for l, h, q in zip(lo, hi, off))] = (
            (box != 0) & (box != label_value))
    return out


def _extract(sub, off, A, o, step, p, what, n_vox):
    """Steps 3-9 of the pipeline on the cleaned, cropped mask ``sub``: (TriSurface, info)."""
    v_ref, f_ref = _marching_cubes(sub, off, A, o, 0.0)
    target_volume = mesh_volume(v_ref, f_ref)
    level, change_at_half = 0.5, 0.0

    def smooth(v, f):
        if p.smoothing != "taubin":
            return v
        return taubin_smooth(v, f, p.smoothing_iterations, p.taubin_lambda, p.taubin_mu)

    if p.presmooth_sigma_vox > 0 or np.any(step > 1):
        field = _blurred_field(sub, p.presmooth_sigma_vox, step)
        if field.max() <= 0.5:
            raise MeshError(f"{what}: the structure is too thin to survive the Gaussian "
                            f"presmoothing (sigma {p.presmooth_sigma_vox} voxels); lower "
                            f"presmooth_sigma_vox")
        v, f, level, change_at_half = _volume_matched_mc(
            field, off, step, A, o, target_volume, p.presmooth_sigma_vox, smooth,
            max_iter=4 if p.volume_matched_level else 0)
        del field
    else:
        v, f = smooth(v_ref, f_ref), f_ref
    del v_ref, f_ref
    n_mc = len(f)
    v, f = _decimate(v, f, p.target_edge_mm)
    v, f = _repair(v, f)
    if p.smoothing == "taubin" and p.post_smoothing_iterations > 0:
        v = taubin_smooth(v, f, p.post_smoothing_iterations, p.taubin_lambda, p.taubin_mu)
    if not is_watertight(f):
        raise MeshError(f"{what}: the surface could not be made watertight ({len(f)} faces)")
    if mesh_volume(v, f) < 0:
        f = f[:, ::-1].copy()
    change = mesh_volume(v, f) / target_volume - 1.0
    if abs(change) > p.max_volume_change:
        raise MeshError(f"{what}: smoothing and decimation changed the enclosed volume by "
                        f"{100 * change:+.1f} % (limit {100 * p.max_volume_change:.1f} %); "
                        f"use less smoothing")
    v = _restore_volume(v, f, target_volume)
    info = {"n_voxels": n_vox, "n_voxels_meshed": int(np.count_nonzero(sub)),
            "marching_cubes_step": [int(x) for x in step],
            "marching_cubes_faces": int(n_mc), "presmooth_level": float(level),
            "smoothed_volume_change_at_level_0.5": float(change_at_half),
            "volume_change_before_restore": float(change),
            "reference_volume_mm3": float(target_volume)}
    return TriSurface(v, f), info


def _sample_points(v, f, n: int, rng) -> np.ndarray:
    """n points uniformly distributed by area on the triangles."""
    a = v[f[:, 0]]
    ab, ac = v[f[:, 1]] - a, v[f[:, 2]] - a
    w = 0.5 * np.linalg.norm(np.cross(ab, ac), axis=1)
    if w.sum() <= 0:
        return v.copy()
    t = rng.choice(len(f), size=n, p=w / w.sum())
    r1, r2 = rng.random(n), rng.random(n)
    flip = r1 + r2 > 1
    r1[flip], r2[flip] = 1 - r1[flip], 1 - r2[flip]
    return a[t] + r1[:, None] * ab[t] + r2[:, None] * ac[t]


def _distance_to(points: np.ndarray, surf: TriSurface) -> np.ndarray:
    """Unsigned exact point-to-surface distances (VTK implicit polydata distance)."""
    import pyvista as pv

    mesh = pv.PolyData(np.asarray(surf.vertices, float),
                       np.hstack([np.full((len(surf.faces), 1), 3), surf.faces]).ravel())
    pts = pv.PolyData(points)
    d = pts.compute_implicit_distance(mesh)["implicit_distance"]
    return np.abs(np.asarray(d, dtype=float))


def _dstats(d: np.ndarray) -> dict:
    return {"mean": float(d.mean()), "p95": float(np.percentile(d, 95)), "max": float(d.max())}


def surface_distance(a: TriSurface, b: TriSurface, n_samples: int | None = None,
                     seed: int = 0) -> dict:
    """Distances between two surfaces [mm] from exact closest-point queries.

    Points are sampled uniformly by area on each surface (``n_samples`` each,
    default the number of faces, clipped to 20 000 .. 100 000) plus all vertices (for
    the maxima); each is measured to the closest point of the other surface.

    Returns
    -------
    dict: ``a_to_b`` and ``b_to_a`` (mean, p95, max over area samples; max also
    over vertices) and ``symmetric`` (the two sample sets pooled; max =
    Hausdorff distance), plus ``n_samples``.
    """
    rng = np.random.default_rng(seed)
    out = {}
    pooled = []
    for key, s, t in (("a_to_b", a, b), ("b_to_a", b, a)):
        v, f = np.asarray(s.vertices, float), np.asarray(s.faces, np.int64)
        if len(f) == 0 or len(t.faces) == 0:
            raise MeshError("surface_distance: a surface has no faces")
        n = n_samples or int(min(100_000, max(20_000, len(f))))
        d_s = _distance_to(_sample_points(v, f, n, rng), t)
        d_v = _distance_to(v, t)
        st = _dstats(d_s)
        st["max"] = float(max(st["max"], d_v.max()))
        out[key] = st
        pooled.append(d_s)
        out.setdefault("n_samples", {})[key] = n
    sym = _dstats(np.concatenate(pooled))
    sym["max"] = max(out["a_to_b"]["max"], out["b_to_a"]["max"])
    out["symmetric"] = sym
    return out


def surface_report(surf: TriSurface, label_img=None, label_value: int | None = None) -> dict:
    """Figures of one surface (JSON-ready).

    Returns
    -------
    dict: ``area_mm2``, ``volume_mm3`` (signed; > 0 outward), ``watertight``,
    ``n_faces``, ``n_vertices``, ``n_components``, ``euler_characteristic``,
    ``mean_edge_mm``, ``n_folded_edges`` (dihedral fold > 120 deg), ``triangle_quality`` (statistics of :func:`tri_quality`
    metrics), and, when ``label_img`` and ``label_value`` are given,
    ``distance_mean_mm`` / ``distance_p95_mm`` / ``distance_max_mm`` (symmetric) and
    ``relative_volume_change`` (both against the voxel boundary), ``voxel_boundary``
    (its area and volume, the label's voxel count and voxel-count volume) and
    ``distance_to_voxel_boundary`` (the full :func:`surface_distance` dict to the
    marching-cubes surface of the unsmoothed binary at 0.5).
    """
    from kneeprep.geometry.quality import summarize, tri_quality

    v, f = np.asarray(surf.vertices, float), np.asarray(surf.faces, np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise MeshError(f"surface_report: expected vertices (n, 3) and faces (m, 3), got "
                        f"{v.shape} and {f.shape}")
    chi, ncomp, n_used = euler_components(f)
    tq = tri_quality(v, f)
    rep = {"area_mm2": mesh_area(v, f), "volume_mm3": mesh_volume(v, f),
           "watertight": is_watertight(f), "n_faces": int(len(f))}
    extra = {}
    if label_img is not None and label_value is not None:
        ref = voxel_boundary_surface(label_img, label_value)
        nvox = int(np.count_nonzero(_label_crop(label_img, label_value, 0)[0]))
        extra["voxel_boundary"] = {"area_mm2": mesh_area(ref.vertices, ref.faces),
                                   "volume_mm3": mesh_volume(ref.vertices, ref.faces),
                                   "n_voxels": nvox,
                                   "voxel_volume_mm3": float(np.prod(label_img.GetSpacing()) * nvox)}
        dist = surface_distance(surf, ref)
        extra["distance_to_voxel_boundary"] = dist
        # flat headline figures first (report tables show the leading columns)
        rep["distance_mean_mm"] = dist["symmetric"]["mean"]
        rep["distance_p95_mm"] = dist["symmetric"]["p95"]
        rep["distance_max_mm"] = dist["symmetric"]["max"]
        rep["relative_volume_change"] = rep["volume_mm3"] / extra["voxel_boundary"]["volume_mm3"] - 1
    rep.update({"n_vertices": n_used, "n_components": ncomp, "euler_characteristic": chi,
                "mean_edge_mm": mean_edge_length(v, f), "n_folded_edges": folded_edges(v, f),
                "triangle_quality": summarize(tq)["metrics"]})
    rep["triangle_quality"]["fraction_min_angle_below_10deg"] = float(
        np.mean(tq["min_angle_deg"] < 10.0))
    rep.update(extra)
    return rep


# --------------------------------------------------------------------------- I/O

def _suffix(path: Path) -> str:
    s = path.suffix.lower()
    if s not in SURFACE_SUFFIXES:
        raise MeshError(f"{path}: unsupported surface format {s!r} "
                        f"(expected one of {', '.join(SURFACE_SUFFIXES)})")
    return s


def read_surface(path: str | os.PathLike) -> TriSurface:
    """Read a triangulated surface (.stl, .vtp, .ply, .obj, .vtk; mm assumed).

    Polygons are triangulated, duplicate points merged.  A missing, unreadable or
    empty file, or one without polygons, raises MeshError naming the file.
    """
    import pyvista as pv

    path = Path(path)
    _suffix(path)
    if not path.is_file():
        raise MeshError(f"{path}: file not found")
    if path.stat().st_size == 0:
        raise MeshError(f"{path}: file is empty")
    import vtk

    warn = vtk.vtkObject.GetGlobalWarningDisplay()
    vtk.vtkObject.GlobalWarningDisplayOff()
    cutoff = vtk.vtkLogger.GetCurrentVerbosityCutoff()
    vtk.vtkLogger.SetStderrVerbosity(vtk.vtkLogger.VERBOSITY_ERROR)
    try:
        mesh = pv.read(path)
    except Exception as exc:  # VTK readers raise various types
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise MeshError(f"{path}: cannot read surface: {msg}") from exc
    finally:
        vtk.vtkObject.SetGlobalWarningDisplay(warn)
        vtk.vtkLogger.SetStderrVerbosity(cutoff)
    if isinstance(mesh, pv.UnstructuredGrid):
        mesh = mesh.extract_surface()
    if not isinstance(mesh, pv.PolyData) or mesh.n_cells == 0 or mesh.n_points == 0:
        raise MeshError(f"{path}: no surface polygons found (empty or unreadable file)")
    mesh = mesh.triangulate().clean(tolerance=0.0)
    if mesh.n_cells == 0 or not mesh.is_all_triangles:
        raise MeshError(f"{path}: no triangles found")
    faces = np.asarray(mesh.faces).reshape(-1, 4)[:, 1:].astype(np.int64)
    v = np.asarray(mesh.points, dtype=float)
    if not np.all(np.isfinite(v)):
        raise MeshError(f"{path}: non-finite vertex coordinates")
    return TriSurface(v, faces)


def write_surface(surf: TriSurface, path: str | os.PathLike) -> Path:
    """Write a surface atomically; .stl is binary.  Returns the path."""
    import pyvista as pv

    from kneeprep.io_util import atomic_path

    path = Path(path)
    _suffix(path)
    v, f = np.asarray(surf.vertices, float), np.asarray(surf.faces, np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise MeshError(f"{path}: expected vertices (n, 3) and faces (m, 3), got "
                        f"{v.shape} and {f.shape}")
    mesh = pv.PolyData(v, np.hstack([np.full((len(f), 1), 3), f]).ravel())
    with atomic_path(path) as tmp:
        mesh.save(tmp, binary=True)
    return path


# ------------------------------------------------------------------------- stage

def _read_labels(path: Path):
    try:
        from kneeprep.imaging.io import read_image  # the imaging area's reader
    except ImportError:  # pragma: no cover - fallback while that module is absent
        read_image = None
    if read_image is not None:
        return read_image(path)
    import SimpleITK as sitk

    if not path.exists():
        raise ImageError(f"{path}: file not found")
    try:
        return sitk.ReadImage(str(path))
    except RuntimeError as exc:
        raise ImageError(f"{path}: cannot read image: {str(exc).strip().splitlines()[-1]}") from exc


def run_surfaces(labels_path, mapping: Mapping[str, int], params, out_dir) -> dict:
    """Stage entry: one ``<structure>.stl`` per mapped structure plus
    ``surface_report.json`` in ``out_dir``.

    Everything is written into a temporary sibling directory first and moved
    into place only when every structure succeeded, so a failure leaves the
    previous results untouched.

    Parameters
    ----------
    labels_path : label map (NIfTI / NRRD / MHA ...), physical frame = specimen frame
    mapping : structure name -> label value
    params : SurfaceParams
    out_dir : destination directory

    Returns
    -------
    dict: ``structures`` (names), ``files`` (name -> path), ``report`` (path),
    ``summary`` (name -> area, volume, watertight, n_faces, distance mean/p95/max),
    ``seconds``.

    Raises
    ------
    MeshError naming the structure when a label has no voxels or fails to mesh;
    ImageError when the label map cannot be read.
    """
    from kneeprep.geometry.params import SurfaceParams
    from kneeprep.io_util import write_json_atomic

    t0 = time.perf_counter()
    params = params if params is not None else SurfaceParams()
    labels_path, out_dir = Path(labels_path), Path(out_dir)
    img = _read_labels(labels_path)
    if not mapping:
        raise MeshError(f"{labels_path}: the structure -> label mapping is empty")
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", suffix=".tmp", dir=out_dir.parent))
    try:
        report, files = {}, {}
        for name, value in mapping.items():
            ts = time.perf_counter()
            try:
                surf, info = _label_to_surface(img, int(value), params, name)
            except MeshError as exc:
                raise MeshError(f"{labels_path}: {exc}") from exc
            write_surface(surf, tmp / f"{name}.stl")
            rep = surface_report(surf, img, int(value))
            rep["label"] = int(value)
            rep["extraction"] = info
            rep["seconds"] = time.perf_counter() - ts
            report[name] = rep
            files[name] = out_dir / f"{name}.stl"
        doc = {"labels": str(labels_path), "frame": "image physical frame (ITK LPS), mm",
               "params": params.model_dump(), "structures": report}
        write_json_atomic(tmp / "surface_report.json", doc)
        # swap directories: old results survive until the new ones are complete
        old = None
        if out_dir.exists():
            old = out_dir.with_name(f".{out_dir.name}.old.{os.getpid()}.{time.time_ns()}")
            os.replace(out_dir, old)
        try:
            os.replace(tmp, out_dir)
        except BaseException:
            if old is not None:
                os.replace(old, out_dir)
            raise
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    keys = ("area_mm2", "volume_mm3", "watertight", "n_faces", "distance_mean_mm",
            "distance_p95_mm", "distance_max_mm")
    summary = {n: {k: r[k] for k in keys} for n, r in report.items()}
    return {"structures": list(report), "files": {k: str(v) for k, v in files.items()},
            "report": str(out_dir / "surface_report.json"), "summary": summary,
            "seconds": time.perf_counter() - t0}

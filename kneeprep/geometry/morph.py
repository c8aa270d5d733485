"""Morph a hex template onto a specimen's cartilage or meniscus surface.

Pipeline of :func:`morph_template` (lengths mm, all in the target's frame):

1. target check and repair (holes, flipped or inconsistent normals -> repaired with a warning,
   or :class:`~kneeprep.errors.MeshError` when ``params.repair`` is False or it cannot be fixed);
2. rigid then affine alignment of the template to the target: initial orientation from the
   anatomical axes of the frame (or PCA), centroid and size, then ICP with symmetric closest-point
   correspondences; the rotation away from the anatomical orientation, the scale factors and the
   residual are checked (a template that does not fit -> MeshError);
3. non-rigid registration of the template boundary: iterated Gaussian-RBF fits of symmetric,
   normal-compatible correspondences with a shrinking kernel, applied to every node;
4. the target is split into the parts the template faces map to (cartilage: articular / deep /
   side, from the underlying bone surface when given; menisci: superior, inferior, periphery,
   inner rim, horn ends), and each boundary node is projected exactly onto its part; interior
   nodes follow by harmonic (graph-Laplacian) interpolation of the boundary displacement;
5. quality-guarded smoothing: Laplacian moves of interior nodes, boundary nodes sliding on their
   part of the target (re-projected after every sweep), moves that would lower an element's
   scaled Jacobian below the guard are undone.

Open targets: cartilage given as an open articular sheet (e.g. lenhart2015) needs the bone (or
subchondral-bone) surface: the articular face goes onto the sheet, its rim onto the sheet's
boundary, the deep face onto the bone.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from kneeprep.errors import MeshError
from kneeprep.geometry.mesh_params import FRAME_AXES, MeshParams
from kneeprep.geometry.templates import HexTemplate, face_nodes
from kneeprep.model.model import TriSurface

HEX_EDGES = np.array([[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4],
                      [0, 4], [1, 5], [2, 6], [3, 7]])

def face_normals(v: np.ndarray, f: np.ndarray, unit: bool = True) -> np.ndarray:
    """(m, 3) face normals (right-hand rule on the vertex order)."""
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    if unit:
        n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    return n


def vertex_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """(n, 3) area-weighted unit vertex normals."""
    fn = face_normals(v, f, unit=False)
    vn = np.zeros_like(v)
    for k in range(3):
        np.add.at(vn, f[:, k], fn)
    return vn / np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-300)


def closest_on_triangles(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Closest points on triangles (a, b, c) to points p, all (k, 3) (Ericson 2005, 5.1.5)."""
    ab = b - a; ac = c - a; ap = p - a
    d1 = (ab * ap).sum(-1); d2 = (ac * ap).sum(-1)
    bp = p - b; d3 = (ab * bp).sum(-1); d4 = (ac * bp).sum(-1)
    cp = p - c; d5 = (ab * cp).sum(-1); d6 = (ac * cp).sum(-1)
    va = d3 * d6 - d5 * d4; vb = d5 * d2 - d1 * d6; vc = d1 * d4 - d3 * d2
    den = np.where(np.abs(va + vb + vc) > 1e-300, va + vb + vc, 1e-300)
    v = vb / den; w = vc / den
    out = a + ab * v[..., None] + ac * w[..., None]
    # edge regions
    m = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
    t = d1 / np.where(d1 - d3 != 0, d1 - d3, 1); out = np.where(m[..., None], a + ab * t[..., None], out)
    m = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
    t = d2 / np.where(d2 - d6 != 0, d2 - d6, 1); out = np.where(m[..., None], a + ac * t[..., None], out)
    m = (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0)
    t = (d4 - d3) / np.where((d4 - d3) + (d5 - d6) != 0, (d4 - d3) + (d5 - d6), 1)
    out = np.where(m[..., None], b + (c - b) * t[..., None], out)
    # vertex regions
    out = np.where(((d1 <= 0) & (d2 <= 0))[..., None], a, out)
    out = np.where(((d3 >= 0) & (d4 <= d3))[..., None], b, out)
    out = np.where(((d6 >= 0) & (d5 <= d6))[..., None], c, out)
    return out


from numba import njit  # noqa: E402


@njit(cache=True)
def _closest_pt_tri(p, a, b, c, out):
    """Closest point on triangle abc to p (Ericson 2005, 5.1.5), written to out; returns d^2."""
    ab0 = b[0] - a[0]; ab1 = b[1] - a[1]; ab2 = b[2] - a[2]
    ac0 = c[0] - a[0]; ac1 = c[1] - a[1]; ac2 = c[2] - a[2]
    ap0 = p[0] - a[0]; ap1 = p[1] - a[1]; ap2 = p[2] - a[2]
    d1 = ab0 * ap0 + ab1 * ap1 + ab2 * ap2; d2 = ac0 * ap0 + ac1 * ap1 + ac2 * ap2
    if d1 <= 0.0 and d2 <= 0.0:
        out[0] = a[0]; out[1] = a[1]; out[2] = a[2]
    else:
        bp0 = p[0] - b[0]; bp1 = p[1] - b[1]; bp2 = p[2] - b[2]
        d3 = ab0 * bp0 + ab1 * bp1 + ab2 * bp2; d4 = ac0 * bp0 + ac1 * bp1 + ac2 * bp2
        cp0 = p[0] - c[0]; cp1 = p[1] - c[1]; cp2 = p[2] - c[2]
        d5 = ab0 * cp0 + ab1 * cp1 + ab2 * cp2; d6 = ac0 * cp0 + ac1 * cp1 + ac2 * cp2
        vc = d1 * d4 - d3 * d2; vb = d5 * d2 - d1 * d6; va = d3 * d6 - d5 * d4
        if d3 >= 0.0 and d4 <= d3:
            out[0] = b[0]; out[1] = b[1]; out[2] = b[2]
        elif vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
            v = d1 / (d1 - d3) if d1 != d3 else 0.0
            out[0] = a[0] + v * ab0; out[1] = a[1] + v * ab1; out[2] = a[2] + v * ab2
        elif d6 >= 0.0 and d5 <= d6:
            out[0] = c[0]; out[1] = c[1]; out[2] = c[2]
        elif vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
            w = d2 / (d2 - d6) if d2 != d6 else 0.0
            out[0] = a[0] + w * ac0; out[1] = a[1] + w * ac1; out[2] = a[2] + w * ac2
        elif va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:
            dd = (d4 - d3) + (d5 - d6)
            w = (d4 - d3) / dd if dd != 0.0 else 0.0
            out[0] = b[0] + w * (c[0] - b[0]); out[1] = b[1] + w * (c[1] - b[1])
            out[2] = b[2] + w * (c[2] - b[2])
        else:
            sden = va + vb + vc
            den = 1.0 / sden if sden != 0.0 else 0.0
            v = vb * den; w = vc * den
            out[0] = a[0] + ab0 * v + ac0 * w; out[1] = a[1] + ab1 * v + ac1 * w
            out[2] = a[2] + ab2 * v + ac2 * w
    e0 = out[0] - p[0]; e1 = out[1] - p[1]; e2 = out[2] - p[2]
    return e0 * e0 + e1 * e1 + e2 * e2


@njit(cache=True)
def _closest_candidates(p, v, f, cand, best_p, best_d, best_f):
    tmp = np.empty(3)
    for i in range(p.shape[0]):
        for j in range(cand.shape[1]):
            t = cand[i, j]
            d2 = _closest_pt_tri(p[i], v[f[t, 0]], v[f[t, 1]], v[f[t, 2]], tmp)
            if d2 < best_d[i]:
                best_d[i] = d2; best_f[i] = t
                best_p[i, 0] = tmp[0]; best_p[i, 1] = tmp[1]; best_p[i, 2] = tmp[2]


class Surface:
    """A triangle surface with an exact closest-point query (candidate triangles from a k-d
    tree of centroids, grown until no unvisited triangle can be closer)."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        self.v = np.ascontiguousarray(vertices, dtype=float)
        self.f = np.ascontiguousarray(faces, dtype=np.int64)
        tri = self.v[self.f]
        self.centroid = tri.mean(axis=1)
        self.radius = np.linalg.norm(tri - self.centroid[:, None], axis=2).max(axis=1)
        # the few large triangles are always tested, so the search radius stays small
        rm = float(np.median(self.radius)) if len(self.f) else 0.0
        big = np.flatnonzero(self.radius > 3.0 * rm)
        self.big = big[np.argsort(-self.radius[big])][:64]
        small = np.ones(len(self.f), bool); small[self.big] = False
        self.rmax = float(self.radius[small].max()) if small.any() else 0.0
        self.tree = cKDTree(self.centroid)
        self.normals = face_normals(self.v, self.f)

    def closest(self, p: np.ndarray, k: int = 8, k_max: int = 256, exact: bool = False):
        """(points (n,3), distances (n,), face index (n,)) of the closest surface points.

        exact=True: provably exact (unless more than ``k_max`` triangles could be closer);
        exact=False: the best of the 16 triangles with the nearest centroids (used inside the
        iterations; exact on meshes of even triangle size)."""
        if not exact:
            k = k_max = 16
        else:
            return self._closest_exact(p)
        p = np.ascontiguousarray(np.atleast_2d(np.asarray(p, float)))
        n = len(p)
        best_d = np.full(n, np.inf); best_p = np.zeros_like(p); best_f = np.zeros(n, np.int64)
        todo = np.arange(n)
        k = min(k, len(self.f))
        while len(todo):
            dc, idx = self.tree.query(p[todo], k=k)
            idx = np.ascontiguousarray(np.asarray(idx).reshape(len(todo), -1), dtype=np.int64)
            dc = np.asarray(dc).reshape(len(todo), -1)
            if len(self.big) and exact:
                idx = np.ascontiguousarray(np.concatenate(
                    [idx, np.broadcast_to(self.big, (len(todo), len(self.big)))], axis=1))
            bp = best_p[todo]; bd = best_d[todo]; bf = best_f[todo]
            _closest_candidates(p[todo], self.v, self.f, idx, bp, bd, bf)
            best_p[todo] = bp; best_d[todo] = bd; best_f[todo] = bf
            ok = (dc[:, -1] - self.rmax >= np.sqrt(bd)) | (k >= min(len(self.f), k_max))
            todo = todo[~ok]
            k = min(4 * k, len(self.f), k_max)
        return best_p, np.sqrt(best_d), best_f

    def _samples(self):
        """k-d tree of patch centres: every triangle split into n^2 similar sub-triangles
        (n = ceil(radius / median radius)), so every patch has a radius <= r0 and the
        closest-point certificate needs few candidates even on meshes of uneven triangles."""
        if getattr(self, "_stree", None) is None:
            r0 = max(float(np.median(self.radius)), 1e-12)
            nsub = np.maximum(np.ceil(self.radius / r0).astype(np.int64), 1)
            cen, par = [self.centroid[nsub == 1]], [np.flatnonzero(nsub == 1)]
            for ns in np.unique(nsub[nsub > 1]):
                fi = np.flatnonzero(nsub == ns)
                uv = [(i + 1 / 3, j + 1 / 3) for i in range(ns) for j in range(ns - i)]
                uv += [(i + 2 / 3, j + 2 / 3) for i in range(ns - 1) for j in range(ns - 1 - i)]
                uv = np.array(uv) / ns
                a, b, c = (self.v[self.f[fi, q]] for q in range(3))
                pts = (a[:, None] + uv[None, :, :1] * (b - a)[:, None]
                       + uv[None, :, 1:] * (c - a)[:, None])
                cen.append(pts.reshape(-1, 3)); par.append(np.repeat(fi, len(uv)))
            self._scen = np.concatenate(cen)
            self._spar = np.concatenate(par).astype(np.int64)
            self._srad = float((self.radius / nsub).max()) if len(self.f) else 0.0
            self._stree = cKDTree(self._scen)
        return self._stree

    def _closest_exact(self, p, k: int = 16):
        """Exact closest points: candidates from the nearest patch centres, grown until no
        other patch (radius <= r0) can hold a closer point."""
        tree = self._samples()
        p = np.ascontiguousarray(np.atleast_2d(np.asarray(p, float)))
        n = len(p); ns = len(self._scen)
        best_d = np.full(n, np.inf); best_p = np.zeros_like(p); best_f = np.zeros(n, np.int64)
        todo = np.arange(n)
        k = min(k, ns)
        while len(todo):
            dc, idx = tree.query(p[todo], k=k)
            idx = np.asarray(idx).reshape(len(todo), -1)
            dc = np.asarray(dc).reshape(len(todo), -1)
            cand = np.ascontiguousarray(self._spar[idx])
            bp = best_p[todo]; bd = best_d[todo]; bf = best_f[todo]
            _closest_candidates(p[todo], self.v, self.f, cand, bp, bd, bf)
            best_p[todo] = bp; best_d[todo] = bd; best_f[todo] = bf
            ok = (dc[:, -1] - self._srad >= np.sqrt(bd)) | (k >= ns)
            todo = todo[~ok]
            k = min(4 * k, ns)
        return best_p, np.sqrt(best_d), best_f

    def subset(self, face_mask: np.ndarray) -> "Surface":
        f = self.f[face_mask]
        used, inv = np.unique(f, return_inverse=True)
        return Surface(self.v[used], inv.reshape(-1, 3))

    def boundary_edges(self) -> np.ndarray:
        e = np.sort(np.concatenate([self.f[:, [0, 1]], self.f[:, [1, 2]], self.f[:, [2, 0]]]), axis=1)
        u, c = np.unique(e, axis=0, return_counts=True)
        return u[c == 1]

    @property
    def area(self) -> float:
        return float(0.5 * np.linalg.norm(face_normals(self.v, self.f, unit=False), axis=1).sum())


class Polyline:
    """Closest points on a set of segments (e.g. an open sheet's boundary)."""

    def __init__(self, a: np.ndarray, b: np.ndarray):
        self.a = a; self.b = b
        self.mid = 0.5 * (a + b)
        self.half = 0.5 * float(np.linalg.norm(b - a, axis=1).max())
        self.tree = cKDTree(self.mid)

    def closest(self, p: np.ndarray, k: int = 8):
        k = min(k, len(self.a))
        _, idx = self.tree.query(p, k=k)
        idx = idx.reshape(len(p), -1)
        a = self.a[idx]; ab = self.b[idx] - a
        t = np.clip(((p[:, None] - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-300), 0, 1)
        q = a + ab * t[..., None]
        d = np.linalg.norm(q - p[:, None], axis=2)
        j = d.argmin(1); r = np.arange(len(p))
        return q[r, j], d[r, j], idx[r, j]


def signed_volume(v: np.ndarray, f: np.ndarray) -> float:
    """Signed volume [mm^3] enclosed by a closed, consistently oriented triangle surface."""
    return float(np.einsum("ij,ij->i", v[f[:, 0]], np.cross(v[f[:, 1]], v[f[:, 2]])).sum() / 6.0)


# =========================================================================== results
@dataclass
class MorphResult:
    """A morphed hex mesh (target frame, mm) and its report.

    nodes (n, 3) mm; elements (m, 8) int (C3D8 order); element_axes (m, 3, 3) rows = axes 1..3;
    node_sets / element_sets name -> indices; surfaces name -> (k, 2) (element, face);
    report: alignment, warnings, quality summary, distances, volumes, timings (JSON-able).
    """
    nodes: np.ndarray
    elements: np.ndarray
    element_axes: np.ndarray
    node_sets: dict = field(default_factory=dict)
    element_sets: dict = field(default_factory=dict)
    surfaces: dict = field(default_factory=dict)
    report: dict = field(default_factory=dict)


def hex_metrics(nodes: np.ndarray, elements: np.ndarray) -> dict:
    """Per-element quality (kneeprep.geometry.quality.hex_quality): dict of (m,) arrays."""
    from kneeprep.geometry.quality import hex_quality
    return hex_quality(nodes, elements)


def _scaled_jacobian(nodes, elements):
    """Fast min-corner scaled Jacobian, (m,)."""
    from kneeprep.geometry.untangle import corner_sj_min
    return corner_sj_min(np.ascontiguousarray(nodes, dtype=float),
                         np.ascontiguousarray(elements, dtype=np.int64))


# =========================================================================== target handling
def _boundary_loops_length(s: Surface) -> float:
    e = s.boundary_edges()
    if len(e) == 0:
        return 0.0
    # length of the longest loop (connected components of boundary edges)
    import scipy.sparse.csgraph as cg
    n = len(s.v)
    g = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    _, lab = cg.connected_components(g, directed=False)
    L = np.linalg.norm(s.v[e[:, 0]] - s.v[e[:, 1]], axis=1)
    comp = lab[e[:, 0]]
    return float(np.bincount(comp, L).max())


def prepare_target(surface: TriSurface, name: str, allow_open: bool, params: MeshParams,
                   warnings: list) -> tuple[Surface, bool]:
    """Check / repair a target surface.  Returns (Surface, is_open_sheet)."""
    import trimesh
    v = np.asarray(surface.vertices, float); f = np.asarray(surface.faces, np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or len(f) < 20:
        raise MeshError(f"{name}: target surface must have (n,3) vertices and >= 20 (m,3) faces, "
                        f"got {v.shape} and {f.shape}")
    if not np.isfinite(v).all():
        raise MeshError(f"{name}: target surface has non-finite vertex coordinates")
    m = trimesh.Trimesh(v, f, process=True)
    m.update_faces(m.nondegenerate_faces())
    m.remove_unreferenced_vertices()
    parts = m.split(only_watertight=False)
    if len(parts) > 1:
        big = max(parts, key=lambda p: p.area)
        dropped = sum(len(p.faces) for p in parts) - len(big.faces)
        warnings.append(f"{name}: target has {len(parts)} disconnected pieces; kept the largest "
                        f"({len(big.faces)} faces), dropped {dropped} faces")
        m = big
    s = Surface(m.vertices, m.faces)
    loop = _boundary_loops_length(s)
    is_sheet = loop > 0 and loop ** 2 > 2.0 * s.area
    if is_sheet and not allow_open:
        raise MeshError(f"{name}: target surface is an open sheet (boundary loop {loop:.1f} mm, "
                        f"area {s.area:.1f} mm^2); a closed surface is needed for this structure")
    if not is_sheet and loop > 0:
        if not params.repair:
            raise MeshError(f"{name}: target surface has holes (boundary edges of total length "
                            f"{loop:.1f} mm) and repair is off")
        trimesh.repair.fill_holes(m)
        if not m.is_watertight:
            raise MeshError(f"{name}: target surface has holes that could not be filled")
        warnings.append(f"{name}: filled holes in the target surface (longest boundary loop "
                        f"{loop:.1f} mm)")
    before = m.faces.copy()
    trimesh.repair.fix_winding(m)
    if not np.array_equal(before, m.faces):
        if not params.repair:
            raise MeshError(f"{name}: target surface has inconsistently oriented faces")
        warnings.append(f"{name}: re-oriented {int((before != m.faces).any(1).sum())} target "
                        f"faces to a consistent winding")
    if not is_sheet and m.volume < 0:
        if not params.repair:
            raise MeshError(f"{name}: target surface normals point inward (volume {m.volume:.1f})")
        m.invert()
        warnings.append(f"{name}: target normals pointed inward; flipped them")
    return Surface(m.vertices, m.faces), is_sheet


def _anatomical_axes(params: MeshParams):
    if params.axes is not None:
        A = np.asarray(params.axes, float)
        if A.shape != (3, 3):
            raise MeshError(f"mesh.axes: expected 3x3 rows (anterior, superior, right), got {A.shape}")
    elif params.frame == "none":
        return None
    else:
        A = np.asarray(FRAME_AXES[params.frame], float)
    A = A / np.linalg.norm(A, axis=1, keepdims=True)
    if abs(abs(np.linalg.det(A)) - 1) > 1e-3:
        raise MeshError("mesh.axes: rows must be orthonormal")
    if np.linalg.det(A) < 0:
        raise MeshError("mesh.axes: rows (anterior, superior, subject's right) must form a "
                        "right-handed frame")
    return A


# =========================================================================== alignment
def _fit_similarity(X, Y, w=None):
    """Least-squares y = s R x + t (Umeyama, proper rotation)."""
    w = np.ones(len(X)) if w is None else w
    w = w / w.sum()
    mx = w @ X; my = w @ Y
    Xc = X - mx; Yc = Y - my
    C = (Yc * w[:, None]).T @ Xc
    U, S, Vt = np.linalg.svd(C)
    D = np.eye(3); D[2, 2] = np.sign(np.linalg.det(U @ Vt))
    R = U @ D @ Vt
    var = (w * (Xc ** 2).sum(1)).sum()
    s = np.trace(np.diag(S) @ D) / var
    L = s * R
    return L, my - L @ mx


def _fit_affine(X, Y):
    """Least-squares y = L x + t."""
    Xh = np.column_stack([X, np.ones(len(X))])
    M, *_ = np.linalg.lstsq(Xh, Y, rcond=None)
    return M[:3].T, M[3]


def _icp(src, tgt: Surface, tgt_pts, L, t, n_iter, affine_from):
    """Symmetric ICP of points ``src`` onto ``tgt``; returns (L, t, rms)."""
    rms = np.inf
    vtree = cKDTree(tgt.v)
    for it in range(n_iter):
        Y = src @ L.T + t
        d1, jv = vtree.query(Y)
        q = tgt.v[jv]
        tree = cKDTree(Y)
        d2, j = tree.query(tgt_pts)
        X = np.concatenate([src, src[j]])
        Q = np.concatenate([q, tgt_pts])
        # trim the worst 5 % (outliers, partial overlap)
        r = np.concatenate([d1, d2])
        keep = r <= np.quantile(r, 0.95)
        if it >= affine_from:
            L, t = _fit_affine(X[keep], Q[keep])
        else:
            L, t = _fit_similarity(X[keep], Q[keep])
        rms = float(np.sqrt(np.mean(np.concatenate([d1, d2]) ** 2)))
    return L, t, rms


def _rotation_angle_deg(R):
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))


def align(template_pts: np.ndarray, tgt: Surface, A, params: MeshParams, name: str,
          rng=None, affine: bool = True) -> tuple[np.ndarray, np.ndarray, dict]:
    """Affine (or, with ``affine=False``, similarity) alignment (L, t) of template points
    (template frame) to the target."""
    rng = np.random.default_rng(0) if rng is None else rng
    tgt_pts = tgt.v if len(tgt.v) <= 3000 else tgt.v[rng.choice(len(tgt.v), 3000, replace=False)]
    src = template_pts if len(template_pts) <= 3000 else \
        template_pts[rng.choice(len(template_pts), 3000, replace=False)]
    ct = tgt.v.mean(0); cs = src.mean(0)
    size_t = np.sqrt(((tgt_pts - tgt_pts.mean(0)) ** 2).sum(1).mean())
    size_s = np.sqrt(((src - cs) ** 2).sum(1).mean())
    s0 = size_t / size_s
    pca = []
    _, _, Vs = np.linalg.svd(src - cs, full_matrices=False)
    _, _, Vt = np.linalg.svd(tgt_pts - tgt_pts.mean(0), full_matrices=False)
    for sg in ([1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]):
        R = Vt.T @ np.diag(sg) @ Vs
        if np.linalg.det(R) < 0:
            R = Vt.T @ np.diag(np.array(sg) * [1, 1, -1]) @ Vs
        pca.append(R)
    if A is not None:
        # the anatomical orientation, plus the principal-axis orientations close to it
        cands = [A.T] + [R for R in pca
                         if _rotation_angle_deg(A @ R) < 0.5 * params.max_rotation_deg]
    else:
        cands = pca
    best = None
    for R0 in cands:
        L = s0 * R0; t = ct - L @ cs
        n_rigid = max(1, params.icp_iterations // 2)
        L, t, rms = _icp(src, tgt, tgt_pts, L, t, n_rigid, affine_from=n_rigid + 1)
        if best is None or rms < best[2]:
            best = (L, t, rms, R0)
    L, t, rms, _ = best
    R0 = A.T if A is not None else best[3]
    s_sim = float(np.cbrt(np.linalg.det(L)))
    R_sim = L / s_sim
    rot = _rotation_angle_deg(R0.T @ R_sim) if A is not None else None
    n_aff = params.icp_iterations - params.icp_iterations // 2
    L, t, rms = _icp(src, tgt, tgt_pts, L, t, n_aff, affine_from=0 if affine else n_aff + 1)
    U, S, Vt = np.linalg.svd(L)
    R = U @ Vt
    if np.linalg.det(R) < 0:
        raise MeshError(f"{name}: the best affine fit of the template is a reflection: the template "
                        f"is for the other knee side (mirror it with mesh.side)")
    size = float(np.linalg.norm(tgt.v.max(0) - tgt.v.min(0)))
    info = dict(rotation_from_anatomical_deg=rot, similarity_scale=s_sim,
                scale_factors=S.tolist(), rms_mm=rms, rms_relative=rms / size,
                target_size_mm=size, linear_map=L.tolist(), translation=t.tolist())
    lo, hi = params.scale_range
    if S.min() < lo or S.max() > hi:
        raise MeshError(
            f"{name}: target and template differ too much in size: affine scale factors "
            f"{np.round(S, 3).tolist()} outside mesh.scale_range {list(params.scale_range)} "
            f"(target size {size:.1f} mm; wrong units (m vs mm) or wrong structure?)")
    if rot is not None and rot > params.max_rotation_deg:
        raise MeshError(
            f"{name}: template cannot be aligned in its anatomical orientation: the best fit "
            f"rotates it {rot:.0f} deg (> mesh.max_rotation_deg {params.max_rotation_deg}); wrong "
            f"knee side (template not mirrored), wrong frame/axes, or wrong structure")
    if rms / size > params.max_fit_rms:
        raise MeshError(
            f"{name}: template does not fit the target: alignment RMS {rms:.2f} mm = "
            f"{rms / size:.3f} of the target size (> mesh.max_fit_rms {params.max_fit_rms}); "
            f"wrong knee side, wrong structure or a broken surface")
    return L, t, info


# =========================================================================== mesh topology
class _Topo:
    """Boundary classification and adjacency of a template mesh."""

    def __init__(self, t: HexTemplate):
        n = len(t.nodes)
        self.n = n
        self.X0 = np.asarray(t.nodes, float)  # template positions (smoothing weights)
        el = t.elements
        e = el[:, HEX_EDGES].reshape(-1, 2)
        e = np.unique(np.sort(e, axis=1), axis=0)
        self.edges = e
        A = sp.coo_matrix((np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])),
                          shape=(n, n)).tocsr()
        A.data[:] = 1.0
        self.adj = A
        self.parts = list(t.face_parts)
        self.faces = {p: face_nodes(el, t.surfaces[p]) for p in self.parts}
        # node -> part membership matrix (n, P)
        self.member = np.zeros((n, len(self.parts)), bool)
        for k, p in enumerate(self.parts):
            self.member[np.unique(self.faces[p]), k] = True
        self.is_boundary = self.member.any(1)
        bq = np.concatenate([self.faces[p] for p in self.parts])
        self.bquads = bq
        be = np.concatenate([bq[:, [0, 1]], bq[:, [1, 2]], bq[:, [2, 3]], bq[:, [3, 0]]])
        be = np.unique(np.sort(be, axis=1), axis=0)
        self.bedges = be
        # node -> elements
        rows = el.ravel(); cols = np.repeat(np.arange(len(el)), 8)
        self.node_elem = sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, len(el)))


def _node_normals(nodes, quads, n):
    a = nodes[quads]
    fn = np.cross(a[:, 2] - a[:, 0], a[:, 3] - a[:, 1])
    vn = np.zeros((n, 3))
    for k in range(4):
        np.add.at(vn, quads[:, k], fn)
    return vn / np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-300)


# =========================================================================== non-rigid
def _compatible_nearest(tree, pts_normals, query, query_normals, k=8, cos_min=0.3):
    """Nearest point in ``tree`` whose normal is within acos(cos_min) of the query normal."""
    k = min(k, tree.n)
    d, idx = tree.query(query, k=k)
    d = d.reshape(len(query), -1); idx = idx.reshape(len(query), -1)
    ok = (pts_normals[idx] * query_normals[:, None, :]).sum(-1) > cos_min
    first = np.where(ok.any(1), ok.argmax(1), 0)
    r = np.arange(len(query))
    return idx[r, first], d[r, first], ok.any(1)


@njit(cache=True)
def _chol_solve(A, B):
    """Solve A X = B for symmetric positive definite A (n, n), B (n, k) (Cholesky, no BLAS:
    BLAS threads fight over the cores on a loaded machine)."""
    n = A.shape[0]
    L = np.zeros((n, n))
    for j in range(n):
        s = A[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        L[j, j] = np.sqrt(s)
        for i in range(j + 1, n):
            s = A[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            L[i, j] = s / L[j, j]
    X = B.copy()
    for c in range(X.shape[1]):
        for i in range(n):
            s = X[i, c]
            for k in range(i):
                s -= L[i, k] * X[k, c]
            X[i, c] = s / L[i, i]
        for i in range(n - 1, -1, -1):
            s = X[i, c]
            for k in range(i + 1, n):
                s -= L[k, i] * X[k, c]
            X[i, c] = s / L[i, i]
    return X


@njit(cache=True)
def _gauss_apply(X, ctrl, W, sigma):
    out = np.zeros((X.shape[0], 3))
    f = 1.0 / (2.0 * sigma * sigma)
    for i in range(X.shape[0]):
        for j in range(ctrl.shape[0]):
            d0 = X[i, 0] - ctrl[j, 0]; d1 = X[i, 1] - ctrl[j, 1]; d2 = X[i, 2] - ctrl[j, 2]
            w = np.exp(-(d0 * d0 + d1 * d1 + d2 * d2) * f)
            out[i, 0] += w * W[j, 0]; out[i, 1] += w * W[j, 1]; out[i, 2] += w * W[j, 2]
    return out


def _rbf_step(X, ctrl, disp, sigma, reg):
    """Gaussian RBF interpolation (ridge ``reg``) of ``disp`` (k, 3) at ``ctrl`` (k, 3),
    evaluated at X (n, 3)."""
    d2 = ((ctrl[:, None, :] - ctrl[None, :, :]) ** 2).sum(-1)
    K = np.exp(-d2 / (2 * sigma ** 2)) + reg * np.eye(len(ctrl))
    W = _chol_solve(K, np.ascontiguousarray(disp, dtype=float))
    return _gauss_apply(np.ascontiguousarray(X, dtype=float), np.ascontiguousarray(ctrl), W, sigma)


def _subsample(pts, h):
    """Indices of one point per cube of side h."""
    key = np.floor((pts - pts.min(0)) / h).astype(np.int64)
    _, first = np.unique(key, axis=0, return_index=True)
    return np.sort(first)


def nonrigid(X, topo: _Topo, tgt: Surface, tgt_label, node_label_ok, params: MeshParams,
             h: float, src_mask=None, forward_closest: bool = False, stable_ref=None):
    """Iterated Gaussian-RBF registration of the template boundary to the target.

    X (n, 3) nodes (already aligned); tgt_label (nv,) int part index per target vertex (-1 =
    any); node_label_ok (n, P) bool; src_mask: boundary nodes that take part (default all).
    forward_closest: forward correspondences on the closest target point, not vertex
    (kneeprep.geometry.meniscus_tip.closest_forward; S8-H1).  stable_ref (n, 3): control
    points chosen on these (template) positions (kneeprep.geometry.meniscus_reg; S8-H4).
    Returns the moved nodes.
    """
    X = X.copy()
    bnd = np.flatnonzero(topo.is_boundary if src_mask is None else src_mask)
    tv = tgt.v
    tn = vertex_normals(tgt.v, tgt.f)
    ttree = cKDTree(tv)
    diag = float(np.linalg.norm(X.max(0) - X.min(0)))
    n_it = params.nonrigid_iterations
    if n_it == 0:
        return X
    s0 = params.sigma_start * diag; s1 = max(params.sigma_end * h, 1e-3)
    s1 = min(s1, s0)
    sigmas = s0 * (s1 / s0) ** (np.arange(n_it) / max(n_it - 1, 1))
    sc = None
    if stable_ref is not None:  # S8-H4
        from kneeprep.geometry.meniscus_reg import StableControls, diag_of
        sc = StableControls(stable_ref, bnd, topo.edges, n_it, params.sigma_start,
                            params.sigma_end, scale=diag / diag_of(stable_ref))
    for it, sigma in enumerate(sigmas):
        nn = _node_normals(X, topo.bquads, topo.n)
        Y = X[bnd]; Yn = nn[bnd]
        # forward: template boundary node -> compatible target vertex, then exact closest point
        j, _, okf = _compatible_nearest(ttree, tn, Y, Yn)
        if tgt_label is not None:
            lab = tgt_label[j]
            okf &= (lab < 0) | node_label_ok[bnd, np.maximum(lab, 0)]
        fwd = tv[j] - Y
        if forward_closest:
            from kneeprep.geometry.meniscus_tip import closest_forward
            fwd, okf = closest_forward(tgt, Y, Yn, fwd, okf)
        # reverse: each target vertex pulls its compatible nearest template boundary node
        btree = cKDTree(Y)
        i, _, okr = _compatible_nearest(btree, Yn, tv, tn)
        if tgt_label is not None:
            okr &= (tgt_label < 0) | node_label_ok[bnd[i], np.maximum(tgt_label, 0)]
        rev = np.zeros_like(Y); cnt = np.zeros(len(Y))
        np.add.at(rev, i[okr], (tv - Y[i])[okr]); np.add.at(cnt, i[okr], 1)
        disp = np.where(okf[:, None], fwd, 0.0)
        wsum = okf.astype(float)
        has = cnt > 0
        disp[has] = disp[has] + rev[has] / cnt[has, None]
        wsum[has] += 1
        use = wsum > 0
        disp[use] /= wsum[use, None]
        if sc is not None:  # S8-H4
            ctrl, cd = sc.controls(it, Y, Yn, disp, use, max(sigma / 2.5, h))
            X = X + _rbf_step(X, ctrl, cd, sigma, params.rbf_regularization)
            continue
        ci = _subsample(Y[use], max(sigma / 2.5, h))
        if len(ci) > 400:
            ci = ci[np.linspace(0, len(ci) - 1, 400).astype(int)]
        ctrl = Y[use][ci]
        X = X + _rbf_step(X, ctrl, disp[use][ci], sigma, params.rbf_regularization)
    return X


# =========================================================================== parts of the target
#: With a bone, a face is articular where the cosine between its normal and the bone's normal at
#: its closest bone point exceeds this (unless a caller passes its own ``articular_cos``).
ARTICULAR_COS = 0.5


def label_target_parts(tgt: Surface, X, topo: _Topo, bone: Surface | None, kind: str,
                       bone_distance: float, articular_cos: float | None = None) -> np.ndarray:
    """Part index (into topo.parts) of every target face.  With a bone (plates and sheets):
    articular where cos(face normal, bone normal) > ``articular_cos`` (default
    ARTICULAR_COS), deep where the face is within ``bone_distance`` of the bone and the cosine
    is below -0.3, side elsewhere; then a majority vote with the edge neighbours."""
    art_cos = ARTICULAR_COS if articular_cos is None else float(articular_cos)
    c = tgt.centroid; n = tgt.normals
    parts = topo.parts
    if bone is not None and kind in ("plate", "sheet"):
        q, d, fi = bone.closest(c)
        nb = bone.normals[fi]
        # bone normals may point either way: orient them away from the cartilage's bulk
        if np.mean(((c - q) * nb).sum(1)) < 0:
            nb = -nb
        cosb = (n * nb).sum(1)
        lab = np.full(len(c), parts.index("side"))
        lab[(cosb > art_cos)] = parts.index("articular")
        lab[(d < bone_distance) & (cosb < -0.3)] = parts.index("deep")
        return smooth_labels(tgt.f, lab)
    # transfer from the registered template: nearest boundary quad centre, compatible normal
    cen, qn, ql = [], [], []
    for k, p in enumerate(parts):
        a = X[topo.faces[p]]
        cen.append(a.mean(1))
        fn = np.cross(a[:, 2] - a[:, 0], a[:, 3] - a[:, 1])
        qn.append(fn / np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-300))
        ql.append(np.full(len(a), k))
    cen = np.concatenate(cen); qn = np.concatenate(qn); ql = np.concatenate(ql)
    # quads are outward when the template elements are right-handed and faces are S1..S6
    tree = cKDTree(cen)
    j, _, _ = _compatible_nearest(tree, qn, c, n, k=10, cos_min=0.0)
    return smooth_labels(tgt.f, ql[j])


# =========================================================================== projection
class _Projector:
    """Projects nodes onto their target part(s)."""

    def __init__(self, topo: _Topo, tgt: Surface, face_lab, bone: Surface | None, open_sheet: bool):
        self.topo = topo
        P = len(topo.parts)
        self.open_sheet = open_sheet
        self.part_surf = {}
        for k in range(P):
            m = face_lab == k
            if m.any():
                self.part_surf[k] = tgt.subset(m)
        parts = topo.parts
        mem = topo.member
        self.groups = {}  # key -> (node indices, projector callable)
        if open_sheet:
            ia, idp, isd = parts.index("articular"), parts.index("deep"), parts.index("side")
            be = tgt.boundary_edges()
            rim = Polyline(tgt.v[be[:, 0]], tgt.v[be[:, 1]])
            art_only = mem[:, ia] & ~mem[:, isd]
            art_rim = mem[:, ia] & mem[:, isd]
            deep = mem[:, idp]
            self.groups["articular"] = (np.flatnonzero(art_only), tgt.closest)
            self.groups["articular_rim"] = (np.flatnonzero(art_rim), rim.closest)
            self.groups["deep"] = (np.flatnonzero(deep), bone.closest)
        else:
            keys = {}
            for i in np.flatnonzero(topo.is_boundary):
                ks = tuple(k for k in np.flatnonzero(mem[i]) if k in self.part_surf)
                if not ks:
                    ks = tuple(self.part_surf)  # no matching part found: whole target
                keys.setdefault(ks, []).append(i)
            fe = _face_edges(tgt.f)
            for ks, idx in keys.items():
                if len(ks) == 1:
                    fn = self.part_surf[ks[0]].closest
                else:
                    fn = None
                    if len(ks) == 2:  # a template edge: onto the target's part boundary
                        e, fa, fb = fe
                        la, lb = face_lab[fa], face_lab[fb]
                        m = ((la == ks[0]) & (lb == ks[1])) | ((la == ks[1]) & (lb == ks[0]))
                        if m.sum() >= 3:
                            fn = Polyline(tgt.v[e[m, 0]], tgt.v[e[m, 1]]).closest
                    if fn is None:
                        fn = tgt.subset(np.isin(face_lab, ks)).closest
                self.groups["+".join(parts[k] for k in ks)] = (np.array(idx), fn)
        self.fixed = np.zeros(topo.n, bool)
        for idx, _ in self.groups.values():
            self.fixed[idx] = True

    post = None  # optional hook X -> X run after the projections (e.g. re-layering columns)

    def project(self, X):
        X = X.copy()
        for idx, fn in self.groups.values():
            if len(idx):
                X[idx] = fn(X[idx])[0]
        if self.post is not None:
            X = self.post(X)
        return X


def _largest_piece(s: Surface) -> Surface:
    """The connected piece of a surface with the most faces."""
    import scipy.sparse.csgraph as cg
    _, fa, fb = _face_edges(s.f)
    n = len(s.f)
    g = sp.coo_matrix((np.ones(len(fa)), (fa, fb)), shape=(n, n))
    _, lab = cg.connected_components(g, directed=False)
    big = np.bincount(lab).argmax()
    return s.subset(lab == big)


def part_holes(tgt: Surface, face_lab: np.ndarray, part: int, wall, max_perimeter=np.inf):
    """Holes of one part of a closed target: tunnels through a segmented cartilage, or interior
    spots given to the side (thinner than the rim thickness).

    The faces labelled ``wall`` (the side parts) fall into edge-connected pieces; a piece whose
    edges with ``part`` form closed loops (every vertex in an even number of them) and that is
    not the piece with the longest such edges (the outer side wall) is a hole of ``part``.

    Parameters
    ----------
    tgt : Surface
        Closed, consistently oriented target (mm).
    face_lab : (m,) int
        Part index of every target face.
    part : int
        The part whose holes are wanted (e.g. the articular face).
    wall : sequence of int
        The side part indices.
    max_perimeter : float
        Holes with a longer perimeter [mm] are left open (the mesh can follow them).

    Returns
    -------
    capped : Surface or None
        The part's faces plus, per hole, a fan of triangles from the hole's edges to their
        centroid, oriented like the part (None when there is no hole).
    hole_edges : (k, 2) int
        Target vertex pairs (sorted) of the capped holes' edges.
    n_holes : int
    """
    import scipy.sparse.csgraph as cg
    ee, fa, fb = _face_edges(tgt.f)
    isw = np.isin(face_lab, wall)
    m = len(tgt.f)
    ww = isw[fa] & isw[fb]
    g = sp.coo_matrix((np.ones(int(ww.sum())), (fa[ww], fb[ww])), shape=(m, m))
    _, comp = cg.connected_components(g, directed=False)
    # edges between a wall face and a face of the part
    pa = (face_lab[fa] == part) & isw[fb]
    pb = (face_lab[fb] == part) & isw[fa]
    pf = np.where(pa, fa, fb)[pa | pb]          # the part's face of each edge
    wc = comp[np.where(pa, fb, fa)[pa | pb]]    # the wall piece on the other side
    ed = ee[pa | pb]
    if len(ed) == 0:
        return None, np.zeros((0, 2), np.int64), 0
    ln = np.linalg.norm(tgt.v[ed[:, 0]] - tgt.v[ed[:, 1]], axis=1)
    pieces = np.unique(wc)
    tot = np.array([ln[wc == k].sum() for k in pieces])
    outer = pieces[np.argmax(tot)]
    fans, hole_e, V, n = [], [], [], len(tgt.v)
    for k in pieces:
        if k == outer:
            continue
        sel = np.flatnonzero(wc == k)
        if len(sel) < 3 or (np.bincount(ed[sel].ravel()) % 2).any():
            continue  # an open chain: a piece of the outer wall, not a hole
        if ln[sel].sum() > max_perimeter:
            continue
        # orient each edge as it runs in the part's face, the fan triangle runs the other way
        f = tgt.f[pf[sel]]
        a, b = ed[sel, 0], ed[sel, 1]
        fwd = np.zeros(len(sel), bool)
        for i in range(3):
            fwd |= (f[:, i] == a) & (f[:, (i + 1) % 3] == b)
        V.append(tgt.v[np.unique(ed[sel])].mean(0))
        fans.append(np.column_stack([np.where(fwd, b, a), np.where(fwd, a, b),
                                     np.full(len(sel), n)]))
        hole_e.append(ed[sel]); n += 1
    if not fans:
        return None, np.zeros((0, 2), np.int64), 0
    capped = Surface(np.concatenate([tgt.v, np.array(V)]),
                     np.concatenate([tgt.f[face_lab == part]] + fans))
    return capped, np.concatenate(hole_e), len(fans)


def _face_edges(f):
    """Interior edges of a triangle mesh with their two faces: (edges (k,2), face_a, face_b)."""
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    fid = np.tile(np.arange(len(f)), 3)
    key = np.sort(e, axis=1)
    order = np.lexsort((key[:, 1], key[:, 0]))
    key = key[order]; fid = fid[order]
    same = np.all(key[1:] == key[:-1], axis=1)
    i = np.flatnonzero(same)
    return key[i], fid[i], fid[i + 1]


def smooth_labels(f, lab, n_iter=3):
    """Majority vote of each face's label with its edge neighbours (removes speckle)."""
    _, fa, fb = _face_edges(f)
    P = int(lab.max()) + 1
    for _ in range(n_iter):
        votes = np.zeros((len(f), P))
        votes[np.arange(len(f)), lab] += 1.5
        np.add.at(votes, (fa, lab[fb]), 1.0)
        np.add.at(votes, (fb, lab[fa]), 1.0)
        lab = votes.argmax(1)
    return lab


def _harmonic(X_old, X_new_fixed, fixed, adj):
    """Harmonic interpolation of the displacement of the fixed nodes to the free ones."""
    u = X_new_fixed - X_old
    free = np.flatnonzero(~fixed)
    if len(free) == 0:
        return X_new_fixed
    deg = np.asarray(adj.sum(1)).ravel()
    Lap = sp.diags(deg) - adj
    Lff = Lap[free][:, free].tocsc()
    Lfb = Lap[free][:, np.flatnonzero(fixed)]
    from scipy.sparse.linalg import splu
    lu = splu(Lff)
    rhs = -(Lfb @ u[fixed])
    out = X_new_fixed.copy()
    out[free] = X_old[free] + lu.solve(rhs)
    return out


def _harmonic_extend(A, values, known):
    """Values (n,) known on ``known`` extended to the other nodes of the graph with adjacency A
    (n, n) as the discrete harmonic function (each unknown = mean of its neighbours); a piece
    of the graph without known values gets their median."""
    from scipy.sparse.linalg import spsolve
    out = np.where(known, values, np.median(values[known]))
    u = np.flatnonzero(~known)
    if len(u) == 0:
        return out
    deg = np.asarray(A.sum(1)).ravel()
    L = (sp.diags(deg) - A).tocsr()
    Luu = L[u][:, u] + sp.diags(np.where(deg[u] > 0, 0.0, 1.0)) * 1e-12
    rhs = -(L[u][:, np.flatnonzero(known)] @ values[known])
    import scipy.sparse.csgraph as cg
    _, lab = cg.connected_components(L[u][:, u] != 0, directed=False)
    # pieces with no known neighbour keep the median (their Laplacian block is singular)
    touch = np.zeros(lab.max() + 1, bool)
    np.logical_or.at(touch, lab, np.asarray(abs(L[u][:, np.flatnonzero(known)]).sum(1)).ravel() > 0)
    ok = touch[lab]
    if ok.any():
        sub = np.flatnonzero(ok)
        out[u[sub]] = spsolve(Luu[sub][:, sub].tocsc(), rhs[sub])
    return out


# =========================================================================== smoothing
def _smoothing_operators(topo: _Topo, proj: _Projector):
    """Row-normalised neighbour-averaging matrices: interior (all edges), boundary nodes (their
    boundary edges within the same group)."""
    n = topo.n
    group_of = -np.ones(n, int)
    for g, (idx, _) in enumerate(proj.groups.values()):
        group_of[idx] = g
    # interior / free nodes: all neighbours
    rows, cols = [], []
    e = topo.edges
    free = group_of < 0
    for a, b in ((e[:, 0], e[:, 1]), (e[:, 1], e[:, 0])):
        m = free[a]
        rows.append(a[m]); cols.append(b[m])
    # boundary: neighbours along boundary edges in the same group (face nodes of a group whose
    # key has more parts are edge nodes: they only see nodes of the same group)
    be = topo.bedges
    for a, b in ((be[:, 0], be[:, 1]), (be[:, 1], be[:, 0])):
        m = (group_of[a] >= 0) & (group_of[a] == group_of[b])
        rows.append(a[m]); cols.append(b[m])
    rows = np.concatenate(rows); cols = np.concatenate(cols)
    cnt = np.bincount(rows, minlength=n)
    M = sp.csr_matrix((_template_weights(topo, rows, cols), (rows, cols)), shape=(n, n))
    wsum = np.asarray(M.sum(1)).ravel()
    # corner-like boundary nodes (an edge group node with != 2 same-group neighbours) stay put
    movable = cnt > 0
    key_parts = {g: k.count("+") + 1 for g, k in enumerate(proj.groups)}
    for g, (idx, _) in enumerate(proj.groups.values()):
        if key_parts[g] > 1 or list(proj.groups)[g].endswith("_rim"):
            movable[idx[cnt[idx] != 2]] = False
    inv = np.where(cnt > 0, 1.0 / np.maximum(wsum, 1e-300), 0.0)
    return sp.diags(inv) @ M, movable


def _template_weights(topo: _Topo, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Smoothing weight of each edge (a, b): 1 / its template length (relative to the median),
    or 1 everywhere when ``SMOOTH_TEMPLATE_WEIGHTS`` is off."""
    if not SMOOTH_TEMPLATE_WEIGHTS:
        return np.ones(len(a))
    L = np.linalg.norm(topo.X0[a] - topo.X0[b], axis=1)
    return float(np.median(L)) / np.maximum(L, 1e-12)


#: Weights of the Laplacian smoothing: 1 / template edge length (True: keeps a graded
#: template's grading) or uniform (False, the default: on the six plate meshes of
#: bench/mesh_table.py the 1 / length weights left 15 targets unmet against 12, with the even
#: or a graded ring; see docs/meshing.md).
SMOOTH_TEMPLATE_WEIGHTS = False

#: Meniscus templates (method "project"): re-build the inner stations on the target's cross-
#: sections after the guarded projection (kneeprep.geometry.meniscus_fit.place_sections,
#: keyword options in MENISCUS_STATIONS_OPTS).  Off: on the four meniscus meshes of
#: bench/mesh_table.py every variant tried left more targets unmet (the horns; docs/meshing.md,
#: session 4); kept for experiments.
MENISCUS_STATIONS = False
MENISCUS_STATIONS_OPTS: dict = {}
#: Meniscus inner rim (MeshParams.meniscus_rim_height > 0; kneeprep.geometry.meniscus_rim):
#: largest shift of the inner rim in radial columns, and the scaled-Jacobian guard of a
#: station's re-spacing (docs/meshing.md, "Session 5, menisci").
MENISCUS_RIM_MAX_SHIFT = 1.0
MENISCUS_RIM_GUARD = 0.5
#: Meniscus horns (MeshParams.meniscus_horn_stations): the moved end cap slides on its own
#: face (True) or goes onto the target's relabelled end-cap part, the cut-off tip (False)
MENISCUS_HORN_CAP_OWN = True
#: Meniscus horns: an end whose upright columns invert an element is laid out once more flat
#: (meniscus_horn.reparam_horns retry_flat; S6-H4)
MENISCUS_HORN_RETRY_FLAT = True
#: Meniscus horns: the re-spaced ("keep") ends are carried out along the horn by this fraction
#: of the cap's reach to the target's tip, ramped over MENISCUS_HORN_EXTEND_RAMP stations
#: (meniscus_horn.extend_to_tip; S7-H1; 0.3 -> 0.5 in S9-H1 with the noise-stable
#: registration); 0 = off.  _CUT: the cut ends too; _PROJECT: a guarded projection after it
MENISCUS_HORN_EXTEND = 0.5
MENISCUS_HORN_EXTEND_RAMP = 8
MENISCUS_HORN_EXTEND_CUT = False
MENISCUS_HORN_EXTEND_PROJECT = False
#: Meniscus horns: the columns of the last this many stations of a re-placed end fitted to the
#: target's thickness along themselves (meniscus_tip.fit_tip_columns, options
#: meniscus_tip.TIP_*; S8-H1); 0 = off.  _CUT: the cut ends too
MENISCUS_TIP_COLUMNS = 8
MENISCUS_TIP_COLUMNS_CUT = False
#: Menisci: the registration's forward correspondences on the closest target point instead of
#: the nearest compatible target vertex (meniscus_tip.closest_forward; S8-H1; on since S9-H1)
MENISCUS_NONRIGID_CLOSEST = True
#: meniscus registration: noise-stable control points (kneeprep.geometry.meniscus_reg; S8-H4;
#: on since S9-H1, with the AR refinement and the meniscus search settings of face_fit_max)
MENISCUS_NONRIGID_STABLE = True


def _fit_gate(kind: str, patellar_closed: bool = False):
    """Distance gate of the quality search and the worst-sample refinement (a factor of
    max_max_distance; None = face_fit_max.MAX_FIT_UPTO): wider for menisci
    (face_fit_max.MAX_FIT_UPTO_MENISCUS; S6-H7) and, with ``patellar_closed``, on the closed
    patellar path (closed_patellar.FIT_UPTO; S12-G)."""
    from kneeprep.geometry import closed_patellar
    from kneeprep.geometry import face_fit_max as ffm
    if kind == "meniscus":
        return ffm.MAX_FIT_UPTO_MENISCUS
    if patellar_closed and closed_patellar.FIT_UPTO > 0:
        return closed_patellar.FIT_UPTO
    return None


def _aspect_fit_applies(kind: str) -> bool:
    """True when the aspect-ratio search (face_fit_max.refine_aspect_of) runs after the quality
    search outside the closed patellar path (which has its own, closed_patellar.FINISH_AR_FIT):
    for menisci, with face_fit_max.MENISCUS_AR_FIT (S9-H1)."""
    from kneeprep.geometry import face_fit_max as ffm
    return kind == "meniscus" and bool(ffm.MENISCUS_AR_FIT)


def smooth(X, elements, topo: _Topo, proj: _Projector, n_iter: int, guard: float = 0.5,
           omega: float = 0.5, operators=None):
    """Quality-guarded Laplacian smoothing with boundary nodes sliding on the target
    (``operators``: (averaging matrix, movable mask) in place of :func:`_smoothing_operators`)."""
    M, movable = _smoothing_operators(topo, proj) if operators is None else operators
    sj = _scaled_jacobian(X, elements)
    for _ in range(n_iter):
        Xn = X.copy()
        avg = M @ X
        Xn[movable] = X[movable] + omega * (avg[movable] - X[movable])
        Xn = proj.project(Xn)
        # undo the moves of the nodes of spoilt elements until none is left (each round
        # undoes at least one node, so this ends; undoing one element's nodes can spoil a
        # neighbour, hence the loop)
        while True:
            sjn = _scaled_jacobian(Xn, elements)
            bad = (sjn < np.minimum(sj, guard)) & (sjn < sj - 1e-9)
            if not bad.any():
                break
            nodes_bad = np.unique(elements[bad])
            nodes_bad = nodes_bad[(Xn[nodes_bad] != X[nodes_bad]).any(1)]
            if len(nodes_bad) == 0:
                break
            Xn[nodes_bad] = X[nodes_bad]
        sj = _scaled_jacobian(Xn, elements)
        X = Xn
    return X


def project_guarded(X, elements, topo: _Topo, proj, n_steps: int = 6, guard: float = 0.5):
    """Move the boundary nodes onto their target parts in ``n_steps`` increments, the interior
    following harmonically; increments that would push an element's scaled Jacobian below
    min(its current value, ``guard``) are undone for that element's nodes (so a valid mesh stays
    valid; nodes held back are reported by the distance figures)."""
    sj = _scaled_jacobian(X, elements)
    for s in range(n_steps):
        full = proj.project(X)
        frac = 1.0 / (n_steps - s)
        Xb = X.copy()
        Xb[proj.fixed] = X[proj.fixed] + frac * (full[proj.fixed] - X[proj.fixed])
        Xn = _harmonic(X, Xb, proj.fixed, topo.adj)
        for _ in range(6):
            sjn = _scaled_jacobian(Xn, elements)
            bad = (sjn < np.minimum(sj, guard)) & (sjn < sj - 1e-9)
            if not bad.any():
                break
            nb = np.unique(elements[bad])
            Xn[nb] = X[nb]
        X = Xn
        sj = _scaled_jacobian(X, elements)
    return X


def aspect_ratios(Y: np.ndarray, elements: np.ndarray) -> np.ndarray:
    """Longest / shortest edge (m,) of hex8 elements (m, 8) at node positions Y (n, 3) (the
    quality report's aspect ratio, without its 0/0 handling; the face fits' AR guard)."""
    L = np.linalg.norm(Y[elements[:, HEX_EDGES[:, 1]]] - Y[elements[:, HEX_EDGES[:, 0]]], axis=2)
    return L.max(1) / np.maximum(L.min(1), 1e-300)


def fit_faces(X, elements, face_sets, n_iter: int = 3, omega: float = 0.4, guard: float = 0.5,
              max_step: float = 0.1, ar_guard: float = 10.0):
    """Least-squares fit of the bilinear boundary faces to their target surfaces.

    A node on a curved target with its faces spanning chords leaves the faces inside a convex
    surface (outside a concave one): volume and distance errors of the order of the sag
    h^2 / (8 R).  Each sweep samples every face of ``face_sets`` (list of (quads (k, 4)
    outward, closest-point function)) at 3 x 3 midpoint-rule points, takes the signed offset of each sample
    from its closest target point along the face normal, and moves every node along its normal
    by the Jacobi (Gauss-Newton) step that zeroes the bilinear-weighted offsets of its samples
    (times ``omega``: 0.4 ~ 1 / 2.38, the ratio sum N / sum N^2 of a node's weights over its
    samples, so a uniform offset is removed in one sweep; at most ``max_step`` mm).  Moves that would lower an element's scaled
    Jacobian below min(its value, ``guard``), or raise its aspect ratio above max(its value,
    ``ar_guard``), are undone node by node.  Nodes then sit off the
    target by a fraction of the sag, with the faces straddling it."""
    n = len(X)
    s = (np.arange(3) + 0.5) / 3  # midpoint rule: equal weights = the face's area integral
    u, v = (a.ravel() for a in np.meshgrid(s, s))
    N = np.stack([(1 - u) * (1 - v), u * (1 - v), u * v, (1 - u) * v], 1)  # (9, 4)
    def aspect(Y):
        return aspect_ratios(Y, elements)
    sj = _scaled_jacobian(X, elements)
    ar = aspect(X)
    for _ in range(n_iter):
        num = np.zeros(n); den = np.zeros(n); nsum = np.zeros((n, 3))
        for quads, fn in face_sets:
            if len(quads) == 0:
                continue
            a = X[quads]
            fnrm = np.cross(a[:, 2] - a[:, 0], a[:, 3] - a[:, 1])
            fnrm /= np.maximum(np.linalg.norm(fnrm, axis=1, keepdims=True), 1e-300)
            P = np.einsum("sk,qkd->qsd", N, a)
            q = fn(P.reshape(-1, 3))[0].reshape(P.shape)
            off = ((P - q) * fnrm[:, None, :]).sum(-1)  # > 0: sample outside the target
            for c in range(4):
                np.add.at(num, quads[:, c], off @ N[:, c])
                np.add.at(den, quads[:, c], float(N[:, c] @ N[:, c]))
                np.add.at(nsum, quads[:, c], fnrm)
        m = den > 0
        if not m.any():
            break
        nn = nsum / np.maximum(np.linalg.norm(nsum, axis=1, keepdims=True), 1e-300)
        step = np.zeros(n)
        step[m] = np.clip(-omega * num[m] / den[m], -max_step, max_step)
        Xn = X + step[:, None] * nn
        while True:
            sjn = _scaled_jacobian(Xn, elements)
            arn = aspect(Xn)
            bad = ((sjn < np.minimum(sj, guard)) & (sjn < sj - 1e-9)) | \
                ((arn > np.maximum(ar, ar_guard)) & (arn > ar + 1e-9))
            if not bad.any():
                break
            nb = np.unique(elements[bad])
            nb = nb[(Xn[nb] != X[nb]).any(1)]
            if len(nb) == 0:
                break
            Xn[nb] = X[nb]
        sj = _scaled_jacobian(Xn, elements)
        ar = aspect(Xn)
        X = Xn
    return X


def _n_inverted(X, elements) -> int:
    """Number of elements with a non-positive corner determinant."""
    from kneeprep.geometry.untangle import _corner_dets
    return int((_corner_dets(np.ascontiguousarray(X, float),
                             np.ascontiguousarray(elements, np.int64)).min(1) <= 0).sum())


def _untangle(X, elements, proj, p: MeshParams):
    """kneeprep.geometry.untangle.untangle with the projector's node groups (boundary nodes
    slide on their target parts) and column coupling."""
    from kneeprep.geometry.untangle import untangle
    return untangle(X, elements, proj.groups, fixed=getattr(proj, "fixed", None),
                    coupled=getattr(proj, "coupled", None), post=getattr(proj, "post", None),
                    n_sweeps=p.untangle_iterations, beta_frac=p.untangle_beta)


def _relaxed_rim(proj, X, elements):
    """A copy of a column-fit projector in which the rim nodes of the inverted elements
    (groups ``top_rim`` / ``bottom_rim``) slide on the face they bound (``top`` / ``bottom``)
    instead of the rim line: a last resort for an inversion the 1-D rim constraint locks in.
    Returns (projector, number of nodes relaxed)."""
    import copy
    from kneeprep.geometry.untangle import _corner_dets
    det = _corner_dets(np.ascontiguousarray(X, float), np.ascontiguousarray(elements, np.int64))
    bad = np.zeros(len(X), bool); bad[elements[det.min(1) <= 0].ravel()] = True
    pr = copy.copy(proj); pr.groups = dict(proj.groups)
    n = 0
    for rim_key, face_key in (("top_rim", "top"), ("bottom_rim", "bottom")):
        if rim_key not in pr.groups or face_key not in pr.groups:
            continue
        idx, fn = pr.groups[rim_key]
        sel = bad[idx]
        if not sel.any():
            continue
        ffn = pr.groups[face_key][1]
        pr.groups[rim_key] = (idx[~sel], fn)
        pr.groups[face_key + "_relaxed"] = (idx[sel], ffn)
        n += int(sel.sum())
    return pr, n


#: Elements still inverted after the last untangling rounds: their nodes are freed from their
#: target parts for one more untangling, then projected back by a guarded projection
#: (_freed_nodes; session 8).  Reached by no exact test mesh; pyMSKT patellar with 1e-3 mm
#: noise (seed 1): 2 inverted -> see docs/meshing.md, session 8.
FREE_LAST_RESORT = True


def _freed_nodes(proj, X, elements):
    """A copy of a projector in which the nodes of the inverted elements belong to no group
    and are not fixed (they move as interior nodes in the untangling).  Returns (projector,
    number of nodes freed)."""
    import copy
    from kneeprep.geometry.untangle import _corner_dets
    det = _corner_dets(np.ascontiguousarray(X, float), np.ascontiguousarray(elements, np.int64))
    bad = np.zeros(len(X), bool); bad[elements[det.min(1) <= 0].ravel()] = True
    pr = copy.copy(proj)
    pr.groups = {k: ((idx[~bad[idx]], fn) if fn is not None else (idx, fn))
                 for k, (idx, fn) in proj.groups.items()}
    if getattr(proj, "fixed", None) is not None:
        pr.fixed = np.asarray(proj.fixed, bool) & ~bad
    return pr, int(bad.sum())


def _element_score(X, elements, ar_scale: float = 5.0):
    """min(scaled Jacobian, ar_scale / aspect ratio) per element: one number that punishes
    inverted, skewed and (beyond aspect ratio 2 x ar_scale ...) stretched elements."""
    from kneeprep.geometry.untangle import element_score
    return element_score(np.ascontiguousarray(X, dtype=float),
                         np.ascontiguousarray(elements, dtype=np.int64), float(ar_scale))


from kneeprep.geometry.untangle import _greedy_sets  # noqa: E402

_HEX_EDGES_NB = np.ascontiguousarray(HEX_EDGES, dtype=np.int64)


@njit(cache=True)
def _max_edge_nb(X, el, E):
    out = np.empty(el.shape[0])
    for i in range(el.shape[0]):
        m = 0.0
        for k in range(E.shape[0]):
            a = el[i, E[k, 0]]; b = el[i, E[k, 1]]
            d = ((X[a, 0] - X[b, 0]) ** 2 + (X[a, 1] - X[b, 1]) ** 2
                 + (X[a, 2] - X[b, 2]) ** 2)
            if d > m:
                m = d
        out[i] = np.sqrt(m)
    return out


def _max_edge(X, el):
    """Longest of the 12 edges of each hex8 element, (m,) mm."""
    return _max_edge_nb(X, el, _HEX_EDGES_NB)


def _opt_score(X, el, ar_scale: float = 5.0, len_cap: float | None = None):
    """The local optimisation's per-element score: ``_element_score``, capped (when ``len_cap``
    is given) by len_cap / longest edge where it is positive."""
    v = _element_score(X, el, ar_scale)
    if len_cap is None:
        return v
    emax = _max_edge(np.ascontiguousarray(X, dtype=float), np.ascontiguousarray(el, dtype=np.int64))
    # a positive score stays positive (the inverted-element logic reads score <= 0)
    return np.where(v > 0, np.minimum(v, len_cap / np.maximum(emax, 1e-300)), v)


def optimize_quality(X, elements, topo: _Topo, proj, target: float = 0.55, n_iter: int = 12,
                     ar_scale: float = 5.0, len_cap: float | None = None,
                     restarts: int | None = None):
    """Local quality optimisation (untangling included): nodes of elements whose scaled Jacobian
    is below ``target`` try trial moves (14 directions x 2 step sizes, plus the Laplacian
    position); a boundary node's trial is re-projected onto its target part first.  Each node
    keeps the trial that maximises the minimum scaled Jacobian of its elements.  Nodes are moved
    in independent sets (no two in one element), so the evaluation is exact.  ``restarts``
    (None: ``opt_restarts.RESTARTS``, off) > 0: the best of this and that many runs from jittered
    copies of X (kneeprep.geometry.opt_restarts)."""
    from kneeprep.geometry import opt_restarts
    k = opt_restarts.RESTARTS if restarts is None else restarts
    if k > 0:
        return opt_restarts.restarted(optimize_quality, X, elements, topo, proj, k, target=target,
                                      n_iter=n_iter, ar_scale=ar_scale, len_cap=len_cap)[0]
    n = len(X)
    gid = -np.ones(n, int)
    fns = []
    for key, (idx, fn) in proj.groups.items():
        if fn is not None and len(idx):
            gid[idx] = len(fns); fns.append(fn)
    post = getattr(proj, "post", None)
    dirs = np.array([(a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1)
                     if abs(a) + abs(b) + abs(c) in opt_restarts.DIR_NORMS], float)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    # elements each node's move changes (a rim column end moves its column's inner nodes too)
    from kneeprep.geometry.untangle import footprints
    nel = footprints(elements, n, getattr(proj, "coupled", None))
    deg = np.maximum(np.asarray(topo.adj.sum(1)).ravel(), 1)

    def _score(Xs, el):
        return _opt_score(Xs, el, ar_scale, len_cap)
    for _ in range(n_iter):
        sj = _score(X, elements)
        bad = np.flatnonzero(sj < target)
        if len(bad) == 0:
            break
        rest = np.unique(elements[bad])
        # independent sets (first-fit colouring: the same sets as taking greedy maximal
        # independent sets one after the other)
        colour = _greedy_sets(rest.astype(np.int64), nel[rest].astype(np.int64), len(elements))
        sets = [rest[colour == c] for c in range(int(colour.max()) + 1)]
        h = np.median(np.linalg.norm(X[topo.edges[:, 0]] - X[topo.edges[:, 1]], axis=1))
        for nodes in sets:
            lap = (topo.adj[nodes] @ X) / deg[nodes, None]
            inc = nel[nodes]
            allel = np.unique(inc[inc >= 0])
            pos = -np.ones(len(elements), int); pos[allel] = np.arange(len(allel))
            li = np.where(inc >= 0, pos[np.maximum(inc, 0)], -1)
            sub = elements[allel]

            def score(Xt):
                v = _score(Xt, sub)
                return np.where(li >= 0, v[np.maximum(li, 0)], np.inf).min(1)

            def n_inv(Xt):  # inverted elements around each node (score <= 0 <=> SJ <= 0)
                v = _score(Xt, sub)
                return ((li >= 0) & (v[np.maximum(li, 0)] <= 0)).sum(1)
            best_val = score(X)
            best_inv = n_inv(X)
            best_pos = X[nodes].copy()
            trials = [lap - X[nodes]] + [np.broadcast_to(d * st, (len(nodes), 3))
                                         for st in opt_restarts.STEPS * h for d in dirs]
            g = gid[nodes]
            # all trial positions at once; each group's projector is called once per set
            Ys = X[nodes][None] + np.stack([np.broadcast_to(tr, (len(nodes), 3))
                                            for tr in trials])
            for k in np.unique(g[g >= 0]):
                m = g == k
                Ys[:, m] = fns[k](Ys[:, m].reshape(-1, 3))[0].reshape(len(trials), -1, 3)
            for Y in Ys:
                Xt = X.copy()
                Xt[nodes] = Y
                if post is not None:
                    Xt = post(Xt)
                val = score(Xt)
                # a better worst element, and never more inverted ones (a max-min step could
                # trade one deeply inverted element for several slightly inverted ones)
                better = val > best_val + 1e-6
                if (best_val <= 0).any():
                    ni = n_inv(Xt)
                    better &= ni <= best_inv
                    best_inv[better] = ni[better]
                best_val[better] = val[better]; best_pos[better] = Y[better]
            X = X.copy(); X[nodes] = best_pos
            if post is not None:
                X = post(X)
    return X


# =========================================================================== measures
def face_samples_weights(n: int = 5) -> np.ndarray:
    """Bilinear shape functions at an n x n grid of face parameters, corners and edges included.

    Returns
    -------
    ndarray, shape (n * n, 4)
        N[s, c] for sample s and face corner c (corner order 0, 1, 2, 3 counter-clockwise);
        each row sums to 1.
    """
    if n < 2:
        raise ValueError(f"face_samples_weights: n must be >= 2, got {n}")
    s = np.linspace(0.0, 1.0, n)
    u, v = (a.ravel() for a in np.meshgrid(s, s))
    return np.stack([(1 - u) * (1 - v), u * (1 - v), u * v, (1 - u) * v], 1)


def _quad_samples(X, quads, n=3):
    """Points (k n^2, 3) on bilinear quads at an n x n grid of parameters (incl. corners)."""
    return np.einsum("sk,qkd->qsd", face_samples_weights(n), X[quads]).reshape(-1, 3)


def _quads_to_tris(X, quads):
    """Split quads into 4 triangles through the bilinear centre: (vertices, faces)."""
    c = X[quads].mean(1)
    nv = len(X)
    V = np.concatenate([X, c])
    ci = nv + np.arange(len(quads))
    F = np.concatenate([np.column_stack([quads[:, k], quads[:, (k + 1) % 4], ci]) for k in range(4)])
    return V, F


def boundary_distances(X, topo: _Topo, tgt: Surface, bone: Surface | None, open_sheet: bool,
                       face_lab=None, deep_mask=None):
    """Distances [mm] between the mesh boundary and the target.

    mesh_to_target: samples of the boundary quads (3x3 per quad) to the target (open sheet:
    articular face to the sheet, deep face to the bone where the bone lies under it, i.e. the
    deep quads selected by ``deep_mask`` (k,) bool; side faces are not measured).
    target_to_mesh: target vertices to the mesh boundary (open sheet: sheet vertices to the
    articular face).
    """
    if open_sheet:
        art = topo.faces["articular"]; deep = topo.faces["deep"]
        if deep_mask is not None:
            deep = deep[deep_mask]
        s_a = _quad_samples(X, art); s_d = _quad_samples(X, deep)
        d1 = np.concatenate([tgt.closest(s_a, exact=True)[1], bone.closest(s_d, exact=True)[1]])
        V, F = _quads_to_tris(X, art)
        d2 = Surface(V, F).closest(tgt.v, exact=True)[1]
    else:
        bq = topo.bquads
        d1 = tgt.closest(_quad_samples(X, bq), exact=True)[1]
        V, F = _quads_to_tris(X, bq)
        d2 = Surface(V, F).closest(tgt.v, exact=True)[1]
    st = lambda d: dict(mean=float(d.mean()), p99=float(np.quantile(d, 0.99)),  # noqa: E731
                        max=float(d.max()))
    return dict(mesh_to_target=st(d1), target_to_mesh=st(d2))


def target_checks(n_inverted: int, sj_min: float, sj_p1: float, ar_max: float, d_mean: float,
                  d_max: float, volume_error: float, p: MeshParams) -> dict:
    """Pass/fail of each mesh-stage target (the report's ``checks``): no inverted element, the
    element figures, the mesh -> target distances [mm] and the volume error (fraction)."""
    return dict(
        positive_jacobian=n_inverted == 0,
        min_scaled_jacobian=sj_min >= p.min_scaled_jacobian,
        scaled_jacobian_99pct=sj_p1 >= p.scaled_jacobian_p1,
        aspect_ratio=ar_max <= p.max_aspect_ratio,
        mean_distance=d_mean <= p.max_mean_distance,
        max_distance=d_max <= p.max_max_distance,
        volume=abs(volume_error) <= p.max_volume_error)


def sheet_coverage(sheet: Surface, bone: Surface, pts=None):
    """Which points (default: the sheet's vertices) have the bone under them: the closest bone
    point is a foot point (the offset is within 26 deg of the bone normal there), not a point on
    the end of the bone sheet.  Returns (covered (k,) bool, closest points (k, 3), distances (k,))."""
    pts = sheet.v if pts is None else pts
    q, d, fi = bone.closest(pts)
    w = pts - q
    cosb = np.abs((w * bone.normals[fi]).sum(1)) / np.maximum(np.linalg.norm(w, axis=1), 1e-300)
    return (d < 1e-6) | (cosb > 0.9), q, d


def _vertex_adjacency(f, n):
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    A = sp.coo_matrix((np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])),
                      shape=(n, n)).tocsr()
    A.data[:] = 1.0
    return A


@njit(cache=True)
def _ray_candidates(o, d, v, f, cand, t_out):
    """Nearest forward hit (Moller-Trumbore) of rays o + t d (unit d) with the candidate
    triangles cand (k, c) (-1 = none); writes t (inf = miss) to t_out."""
    for i in range(o.shape[0]):
        best = np.inf
        for j in range(cand.shape[1]):
            tr = cand[i, j]
            if tr < 0:
                continue
            a = v[f[tr, 0]]; b = v[f[tr, 1]]; c = v[f[tr, 2]]
            e1 = b - a; e2 = c - a
            px = d[i, 1] * e2[2] - d[i, 2] * e2[1]
            py = d[i, 2] * e2[0] - d[i, 0] * e2[2]
            pz = d[i, 0] * e2[1] - d[i, 1] * e2[0]
            det = e1[0] * px + e1[1] * py + e1[2] * pz
            if abs(det) < 1e-14:
                continue
            inv = 1.0 / det
            s0 = o[i, 0] - a[0]; s1 = o[i, 1] - a[1]; s2 = o[i, 2] - a[2]
            u = (s0 * px + s1 * py + s2 * pz) * inv
            if u < -1e-12 or u > 1 + 1e-12:
                continue
            qx = s1 * e1[2] - s2 * e1[1]; qy = s2 * e1[0] - s0 * e1[2]; qz = s0 * e1[1] - s1 * e1[0]
            w = (d[i, 0] * qx + d[i, 1] * qy + d[i, 2] * qz) * inv
            if w < -1e-12 or u + w > 1 + 1e-12:
                continue
            t = (e2[0] * qx + e2[1] * qy + e2[2] * qz) * inv
            if t > 0 and t < best:
                best = t
        t_out[i] = best


def _ray_hits(bone: Surface, o: np.ndarray, d: np.ndarray, d_closest: np.ndarray):
    """First hits of rays o + t d (unit d (k, 3)) with the bone, searched among the triangles
    near the points at t = 1, 2 and 3 x the closest-point distance (a hit farther than that
    is not accepted by the caller anyway).  Returns (hit points (h, 3), ray indices (h,))."""
    k = min(24, len(bone.f))
    cands = []
    for m in (1.0, 2.0, 3.0):
        _, idx = bone.tree.query(o + (m * d_closest + 0.3)[:, None] * d, k=k)
        cands.append(np.asarray(idx).reshape(len(o), -1))
    cand = np.ascontiguousarray(np.concatenate(cands, axis=1), dtype=np.int64)
    t = np.full(len(o), np.inf)
    _ray_candidates(np.ascontiguousarray(o, float), np.ascontiguousarray(d, float), bone.v,
                    bone.f, cand, t)
    ray = np.flatnonzero(np.isfinite(t))
    return o[ray] + t[ray, None] * d[ray], ray


def sheet_deep_points(sheet: Surface, bone: Surface, snap_covered: bool = False):
    """The deep point under every vertex of an open articular sheet: where its normal (pointing
    to the bone) meets the bone; where the ray misses the bone, or the sheet overhangs the end
    of the bone sheet (no bone under the vertex, :func:`sheet_coverage`), the vertex moved down
    its normal by the thickness extended harmonically from the vertices with a hit.

    ``snap_covered``: a vertex with bone under it (:func:`sheet_coverage`) whose normal ray
    misses the bone (or meets it too far away: the ends of a bone sheet, steep notch walls)
    gets the bone point closest to its extended-thickness deep point, so the deep surface is on
    the bone wherever the bone is under the sheet.

    Returns (deep points (nv, 3) mm, hit (nv,) bool: the point is on the bone).  The sheet's
    triangles over these points are the deep surface that :func:`sheet_volume` measures to and
    that an open sheet's mesh follows where there is no bone."""
    vn = vertex_normals(sheet.v, sheet.f)
    cov, q, dq = sheet_coverage(sheet, bone)
    if np.mean(((q - sheet.v) * vn).sum(1)) < 0:
        vn = -vn
    loc, ray = _ray_hits(bone, sheet.v, vn, dq)
    hit = q.copy()
    dist = np.linalg.norm(loc - sheet.v[ray], axis=1)
    ok = (dist < 3 * np.linalg.norm(q[ray] - sheet.v[ray], axis=1) + 1.0) & cov[ray]
    hit[ray[ok]] = loc[ok]
    known = np.zeros(len(sheet.v), bool); known[ray[ok]] = True
    if (~known).any() and known.any():  # no bone along the normal: extended thickness
        th = np.zeros(len(sheet.v)); th[ray[ok]] = dist[ok]
        t = _harmonic_extend(_vertex_adjacency(sheet.f, len(sheet.v)), th, known)
        hit[~known] = sheet.v[~known] + t[~known, None] * vn[~known]
        if snap_covered and (cov & ~known).any():
            snap = cov & ~known
            hit[snap] = bone.closest(hit[snap])[0]
            known = known | snap
    return hit, known


def sheet_volume(sheet: Surface, bone: Surface, snap_covered: bool = False) -> float:
    """Volume [mm^3] between an open articular sheet and the bone: prisms from each sheet
    triangle to its vertices' deep points (:func:`sheet_deep_points` (``snap_covered`` passed
    on): where the vertex normals meet the bone, else the extended thickness; the rule the
    mesh's deep face follows there)."""
    hit, _ = sheet_deep_points(sheet, bone, snap_covered)
    a, b, c = (sheet.v[sheet.f[:, k]] for k in range(3))
    A, B, C = (hit[sheet.f[:, k]] for k in range(3))
    tet = lambda p, q_, r, s: np.einsum("ij,ij->i", q_ - p, np.cross(r - p, s - p)) / 6.0  # noqa
    vol = tet(a, b, c, A) + tet(b, c, A, B) + tet(c, A, B, C)
    return float(abs(vol.sum()))


def hex_volume(X, elements) -> float:
    return float(hex_metrics(X, elements)["volume"].sum())


# =========================================================================== main entry
def jittered_template(t: HexTemplate, sigma: float, seed: int) -> HexTemplate:
    """A copy of template ``t`` with Gaussian noise of ``sigma`` mm (numpy default_rng(seed))
    on every node: the same topology, sets and axes (the input of a morph restart)."""
    import dataclasses
    rng = np.random.default_rng(seed)
    return dataclasses.replace(t, nodes=np.asarray(t.nodes, float)
                               + rng.normal(0.0, sigma, np.shape(t.nodes)))


def _unmet(report: dict) -> list[str]:
    """Names of the targets a morph report's ``checks`` says are not met."""
    return [k for k, ok in report["checks"].items() if not ok]


def morph_template(template: HexTemplate, target: TriSurface, bone: TriSurface | None = None,
                   params: MeshParams | None = None, name: str | None = None,
                   open_template: HexTemplate | None = None) -> MorphResult:
    """Morph a hex template onto a target surface; while targets are unmet, again from the
    template jittered (``params.restarts``, ``params.restart_jitter``), keeping the mesh with the
    fewest unmet targets.

    The morph after the alignment is a chain of greedy and gradient-based searches whose result
    swings with 1e-3 mm changes of its input (docs/meshing.md: the noise rows; S13-R).  When the
    mesh of the template as it is misses a target, the morph is run again from copies of the
    template (and of ``open_template``) with Gaussian noise of ``params.restart_jitter`` mm on
    every node, seeds 1, 2, ... (the same input gives the same mesh), at most
    ``params.restarts`` times, stopping at the first mesh that meets every target.  A restart
    replaces the kept mesh only when it leaves fewer targets unmet (ties keep the earlier one).
    Every run is measured against the same target with the same checks; the report of the kept
    run is returned, with ``restarts``: the unmet targets (or the error of a restart that
    raised :class:`MeshError`, which is then skipped) and time of each run and which one was
    kept (None when the first run met every target or restarts are off).
    Parameters, return value and errors: :func:`morph_once`.
    """
    p = params or MeshParams()
    t0 = time.perf_counter()
    best = morph_once(template, target, bone, p, name, open_template)
    runs = [dict(seed=None, unmet=_unmet(best.report), time_s=time.perf_counter() - t0)]
    kept = 0
    for i in range(1, p.restarts + 1):
        if not runs[kept]["unmet"]:
            break
        t1 = time.perf_counter()
        try:
            res = morph_once(jittered_template(template, p.restart_jitter, i), target, bone, p,
                             name, None if open_template is None
                             else jittered_template(open_template, p.restart_jitter, i))
        except MeshError as e:  # a failed restart leaves the mesh kept so far as it is
            runs.append(dict(seed=i, error=str(e), time_s=time.perf_counter() - t1))
            continue
        runs.append(dict(seed=i, unmet=_unmet(res.report), time_s=time.perf_counter() - t1))
        if len(runs[-1]["unmet"]) < len(runs[kept]["unmet"]):
            best, kept = res, len(runs) - 1
    best.report["restarts"] = None if len(runs) == 1 else dict(
        runs=runs, kept=kept, jitter_mm=float(p.restart_jitter),
        total_s=time.perf_counter() - t0)
    if kept:
        best.report["warnings"].append(
            f"{best.report['structure']}: the mesh is restart {kept} (template jittered by "
            f"{p.restart_jitter:g} mm, seed {kept}): {len(runs[kept]['unmet'])} target(s) unmet "
            f"instead of {len(runs[0]['unmet'])}")
    return best


def morph_once(template: HexTemplate, target: TriSurface, bone: TriSurface | None = None,
               params: MeshParams | None = None, name: str | None = None,
               open_template: HexTemplate | None = None) -> MorphResult:
    """Morph a hex template onto a target surface (one run; :func:`morph_template` adds the
    restarts).

    Parameters
    ----------
    template : HexTemplate
        Right-knee template (template frame, mm); mirrored here when ``params.side`` is "left".
    target : TriSurface
        The structure's surface (mm, specimen frame): closed, or for cartilage an open
        articular sheet (then ``bone`` is required).
    bone : TriSurface or None
        The underlying bone (or subchondral bone) surface; gives the cartilage's deep face.
    params : MeshParams
        Morphing parameters (orientation frame, iterations, checks).
    name : str
        Name used in messages (default: the template's).
    open_template : HexTemplate or None
        Plate template used instead of ``template`` when ``template`` is a plate and the
        target turns out to be an OPEN articular sheet (right knee, mirrored like
        ``template``; :func:`kneeprep.geometry.templates.load_open_template`); its rim is
        trimmed with ``params.open_template_trim_factor`` and laid out with
        ``params.open_template_rim_cell``.  Closed targets ignore it.

    Returns
    -------
    MorphResult
        Mesh in the target frame with sets, local axes and a report; ``report["warnings"]``
        lists every repair and quality failure (an inverted element is always reported).

    Raises
    ------
    MeshError
        Unusable target, a template that cannot be aligned, sizes that do not match.
    """
    p = params or MeshParams()
    name = name or template.name
    times = {}
    t0 = time.perf_counter()
    warnings: list[str] = []
    t = template
    is_cart = t.kind in ("plate", "sheet")
    tgt, open_sheet = prepare_target(target, name, allow_open=is_cart, params=p, warnings=warnings)
    open_tpl = None  # the open-sheet plate template used instead of ``template``
    if open_sheet and open_template is not None and t.kind == "plate":
        if open_template.kind != "plate":
            raise MeshError(f"{name}: open-sheet template {open_template.name!r} is a "
                            f"{open_template.kind} template, expected a plate")
        t = open_template; open_tpl = open_template.name
    mirrored = t.side != p.side  # the template of the other knee: its mirror image
    if mirrored:
        t = t.mirrored()
    repair = None
    from kneeprep.geometry import closed_patellar
    patellar_closed = closed_patellar.applies(t, open_sheet, p)
    if patellar_closed:  # closed patellar target: its own path (tunnels plugged, faces mapped)
        p = closed_patellar.effective_params(p)
    # the part labels' articular threshold (its own on the closed patellar path, S12-V)
    art_cos = closed_patellar.ARTICULAR_COS if patellar_closed else None
    if t.kind == "plate" and not open_sheet and p.close_tunnels:  # tunnels -> plugged (genus 0)
        from kneeprep.geometry.repair import repair_plate_target
        tgt, repair = repair_plate_target(tgt, name, p, warnings)
    bsurf = None
    if bone is not None:
        bv = np.asarray(bone.vertices, float); bf = np.asarray(bone.faces, np.int64)
        if bv.ndim != 2 or bv.shape[1] != 3 or len(bf) < 20:
            raise MeshError(f"{name}: bone surface must have (n,3) vertices and >= 20 faces")
        bsurf = Surface(bv, bf)
        # only the bone near the target matters
        dn = cKDTree(tgt.v).query(bsurf.centroid)[0]
        keep = dn < 15.0
        if keep.sum() < 20:
            warnings.append(f"{name}: bone surface is farther than 15 mm from the target; ignored")
            bsurf = None
        else:
            bsurf = bsurf.subset(keep)
    if open_sheet and bsurf is None:
        raise MeshError(f"{name}: target is an open articular sheet; the underlying bone surface "
                        f"is needed for the deep face")
    if open_sheet:
        q, _, _ = bsurf.closest(tgt.centroid)
        if np.mean(((tgt.centroid - q) * tgt.normals).sum(1)) < 0:
            tgt = Surface(tgt.v, tgt.f[:, ::-1])  # articular normals point away from the bone
    times["prepare_s"] = time.perf_counter() - t0
    topo = _Topo(t)
    A = _anatomical_axes(p)
    # ---- alignment
    t1 = time.perf_counter()
    if open_sheet:
        src_mask = topo.member[:, topo.parts.index("articular")]
    else:
        src_mask = topo.is_boundary
    # an open sheet does not constrain the thickness direction: similarity fit only
    # a repaired target is aligned to as the original: the ICP samples target vertices, and
    # the plugs' vertices would change its start and end (scale 1 -> 0.89 on a test plate)
    tgt_al = tgt if repair is None else repair.original
    L, tr, align_info = align(t.nodes[src_mask], tgt_al, A, p, name, affine=not open_sheet)
    if p.check_side:
        # a chiral template must fit better than its mirror image, else the side is wrong
        tm = t.mirrored()
        try:
            _, _, info_m = align(tm.nodes[src_mask], tgt_al, A, p, name, affine=not open_sheet)
            rms_m = info_m["rms_mm"]
        except MeshError:
            rms_m = np.inf
        align_info["rms_mirrored_mm"] = float(rms_m)
        if rms_m < 0.7 * align_info["rms_mm"]:
            raise MeshError(
                f"{name}: the template fits the target much better mirrored (alignment RMS "
                f"{rms_m:.2f} mm against {align_info['rms_mm']:.2f} mm): the template is for "
                f"the other knee side, or mesh.side ({p.side}) is wrong")
    X = t.nodes @ L.T + tr
    closed_tgt = None
    if CLOSED_SHEET_CUT and t.kind == "sheet" and not open_sheet and bsurf is not None:
        # closed target of the sheet template: mesh its articular part as an open sheet over
        # its deep part (aligned on the whole closed target above)
        fl0 = label_target_parts(tgt, X, topo, bsurf, t.kind, p.bone_distance)
        closed_tgt = tgt
        tgt, bsurf = cut_closed_sheet(tgt, fl0, topo.parts)
        open_sheet = True
        src_mask = topo.member[:, topo.parts.index("articular")]
    times["align_s"] = time.perf_counter() - t1
    h = float(np.median(np.linalg.norm(X[topo.edges[:, 0]] - X[topo.edges[:, 1]], axis=1)))
    # ---- non-rigid
    t2 = time.perf_counter()
    tgt_vlabel = None
    if not open_sheet and bsurf is not None and is_cart:
        fl = label_target_parts(tgt, X, topo, bsurf, t.kind, p.bone_distance, art_cos)
        tgt_vlabel = np.zeros(len(tgt.v), int)
        tgt_vlabel[tgt.f[:, 0]] = fl; tgt_vlabel[tgt.f[:, 1]] = fl; tgt_vlabel[tgt.f[:, 2]] = fl
    X = nonrigid(X, topo, tgt, tgt_vlabel, topo.member, p, h,
                 src_mask=src_mask if open_sheet else None,
                 forward_closest=MENISCUS_NONRIGID_CLOSEST and t.kind == "meniscus",
                 stable_ref=t.nodes if MENISCUS_NONRIGID_STABLE and t.kind == "meniscus"
                 else None)
    times["nonrigid_s"] = time.perf_counter() - t2
    # ---- parts, projection, harmonic interior
    t3 = time.perf_counter()
    if open_sheet:
        face_lab = np.full(len(tgt.f), topo.parts.index("articular"))
    else:
        face_lab = label_target_parts(tgt, X, topo, bsurf if is_cart else None, t.kind,
                                      p.bone_distance, art_cos)
    part_area = {topo.parts[k]: float(tgt.subset(face_lab == k).area) if (face_lab == k).any()
                 else 0.0 for k in range(len(topo.parts))}
    method = p.method if p.method != "auto" else ("project" if t.kind == "meniscus" else "columns")
    rim_cut = None  # meniscus inner rim moved inside the target (meniscus_rim_height)
    horn_info = None  # meniscus posterior horn laid out again (meniscus_horn_stations)
    closed_relay = False  # femoral sheet on a closed target laid out (closed_femoral)
    laplace_info = None  # deep nodes along harmonic field lines (laplace_columns)
    if method == "columns":
        cf = _ColumnFit(t, topo, tgt, face_lab, bsurf, open_sheet, p.rim_thickness,
                        hole_perimeter=HOLE_PERIMETER_H * h, sheet_deep_all=closed_tgt is not None,
                        rim_follow=dict(mode=p.rim_follow, neck=p.rim_neck, sigma=p.rim_sigma,
                                        n_even=p.rim_even, deep=p.rim_follow_deep)
                        if p.rim_follow != "never" else None,
                        open_relax=dict(neck=p.open_plate_neck, sigma=p.open_plate_sigma,
                                        n_even=p.open_template_even if open_tpl
                                        else p.open_plate_even,
                                        rim_cell=p.open_template_rim_cell if open_tpl
                                        else p.open_plate_rim_cell,
                                        n_metric=p.open_plate_metric,
                                        trim_factor=p.open_template_trim_factor if open_tpl
                                        else p.open_plate_trim_factor,
                                        max_aspect_ratio=p.max_aspect_ratio)
                        if p.open_plate_relax else None,
                        closed_relax=dict(faces=p.closed_plate_relax, neck=p.rim_neck,
                                          sigma=p.rim_sigma, n_even=p.rim_even,
                                          rim_cell=p.open_plate_rim_cell,
                                          n_metric=p.open_plate_metric,
                                          fold_tilt=CLOSED_RELAX_FOLD_TILT)
                        if p.closed_plate_relax != "off" and t.kind == "plate" else None)
        if t.kind == "sheet" and not open_sheet and p.closed_sheet_relayout:
            cf.closed_relayout = {}  # top face by a disk map of the articular part (closed_femoral)
            closed_relay = True
        patellar_info = closed_patellar.setup_fit(cf) if patellar_closed else None
        from kneeprep.geometry import laplace_columns
        if laplace_columns.applies(t.name, cf.bot_rim is not None and not open_sheet):
            tb = TOP_BOTTOM[t.kind]
            laplace_info = laplace_columns.setup(cf, tgt, cf.face_lab, topo.parts.index(tb[0]),
                                                 topo.parts.index(tb[1]))
        X = cf.fit(X, n_smooth=p.smooth_iterations, sheet_map=p.sheet_placement == "disk_map" or (
            p.sheet_placement == "auto" and t.kind == "sheet"))
        proj = cf.projector()
        for face, nh in getattr(cf, "holes_capped", {}).items():
            warnings.append(f"{name}: the target's {face} face has {nh} hole(s) (tunnels through "
                            f"the segmented structure, or interior spots thinner than "
                            f"rim_thickness); the mesh bridges them (capped for the fit)")
        if closed_relay:  # pieces of the target left out of the mesh are said
            from kneeprep.geometry.closed_femoral import peninsula_warning
            msg = peninsula_warning(cf.closed_relayout, name)
            if msg:
                warnings.append(msg)
    else:
        proj = _Projector(topo, tgt, face_lab, bsurf, open_sheet)
        X = project_guarded(X, t.elements, topo, proj)
        if t.kind == "meniscus" and (p.meniscus_horn_stations > 0
                                     or p.meniscus_horn_stations_anterior > 0):
            from kneeprep.geometry.meniscus_fit import meniscus_grid
            from kneeprep.geometry.meniscus_horn import cap_retarget, reparam_horns
            X, horn_info = reparam_horns(X, t, (p.meniscus_horn_stations_anterior,
                                                p.meniscus_horn_stations),
                                         p.meniscus_horn_cap, p.meniscus_horn_min_gain, cut=True,
                                         upright=p.meniscus_horn_upright,
                                         cap_mode=p.meniscus_horn_cap_mode,
                                         min_poor=p.meniscus_horn_min_poor,
                                         up=L @ np.array([0.0, 1.0, 0.0]),
                                         retry_flat=MENISCUS_HORN_RETRY_FLAT,
                                         keep_stations=(p.meniscus_horn_keep_stations,) * 2)
            if horn_info["ends_moved"] and MENISCUS_HORN_EXTEND:
                from kneeprep.geometry.meniscus_horn import extend_to_tip
                for e in horn_info["ends_moved"]:  # the caps out to the target's tip
                    if horn_info[e]["cap_mode"] == "keep" or MENISCUS_HORN_EXTEND_CUT:
                        X, horn_info[e]["extend"] = extend_to_tip(
                            X, meniscus_grid(t), e, tgt, MENISCUS_HORN_EXTEND_RAMP,
                            MENISCUS_HORN_EXTEND)
            tip_moved = False
            if MENISCUS_TIP_COLUMNS:  # the last stations' columns onto the target (S8-H1)
                from kneeprep.geometry.meniscus_tip import fit_tip_columns_of
                X, tip_moved = fit_tip_columns_of(X, meniscus_grid(t), horn_info, tgt,
                                                  t.elements, MENISCUS_TIP_COLUMNS,
                                                  MENISCUS_TIP_COLUMNS_CUT)
            if horn_info["ends_moved"] or tip_moved:  # target parts again from the moved horns
                face_lab = label_target_parts(tgt, X, topo, None, t.kind, p.bone_distance)
                proj = _Projector(topo, tgt, face_lab, bsurf if is_cart else None, open_sheet)
                cut_ends = [e for e in horn_info["ends_moved"]
                            if horn_info[e]["cap_mode"] != "keep"]
                if MENISCUS_HORN_CAP_OWN and cut_ends:
                    # the cap slides on itself, not on the cut-off tip ("keep": nothing cut)
                    proj = cap_retarget(X, meniscus_grid(t), proj, cut_ends)
                if MENISCUS_HORN_EXTEND_PROJECT and any(
                        "extend" in horn_info[e] for e in horn_info["ends_moved"]):
                    X = project_guarded(X, t.elements, topo, proj)
        if t.kind == "meniscus" and p.meniscus_rim_height > 0:
            from kneeprep.geometry.meniscus_fit import meniscus_grid
            from kneeprep.geometry.meniscus_rim import lift_inner_rim
            X, proj, rim_cut = lift_inner_rim(X, meniscus_grid(t), proj, t.elements,
                                              p.meniscus_rim_height, MENISCUS_RIM_MAX_SHIFT,
                                              MENISCUS_RIM_GUARD)
        if t.kind == "meniscus" and MENISCUS_STATIONS:
            from kneeprep.geometry import meniscus_fit
            X, proj, _ = meniscus_fit.place_sections(
                X, meniscus_fit.meniscus_grid(t), proj, tgt,
                axis=(tr, L @ np.array([0.0, 1.0, 0.0])), **MENISCUS_STATIONS_OPTS)
    times["project_s"] = time.perf_counter() - t3
    # ---- untangling, smoothing
    t4 = time.perf_counter()
    X, unt = _untangle(X, t.elements, proj, p)
    times["untangle_s"] = time.perf_counter() - t4
    t4b = time.perf_counter()
    if t.kind == "sheet" and open_sheet and SHEET_SMOOTH_RIM_SEEN and method == "columns":
        X = smooth(X, t.elements, topo, proj, p.smooth_iterations // 2,
                   operators=_sheet_smoothing_operators(topo, proj))
    else:
        X = smooth(X, t.elements, topo, proj, p.smooth_iterations // 2)
    if method == "project":  # a last guarded pass brings held-back nodes onto the target
        X = project_guarded(X, t.elements, topo, proj, n_steps=2)
    from kneeprep.geometry import global_opt
    gopt_here = global_opt.ON_CLOSED and not open_sheet and name in global_opt.STRUCTURES
    X = optimize_quality(X, t.elements, topo, proj, target=p.optimize_target,
                         n_iter=0 if gopt_here and global_opt.REPLACE_GREEDY else
                         p.optimize_iterations * (SHEET_OPT_SWEEPS_FACTOR
                                                  if t.kind == "sheet" else 1),
                         ar_scale=(_closed_opt_ar_scale() if closed_relay
                                   else SHEET_OPT_AR_SCALE)
                         if t.kind == "sheet" else 5.0,
                         len_cap=SHEET_OPT_LEN_CAP * h if (t.kind == "sheet" and
                                                           SHEET_OPT_LEN_CAP) else None)
    if _n_inverted(X, t.elements):  # the smoothing never inverts; last passes for leftovers
        n_before = _n_inverted(X, t.elements)
        pr = proj
        for k in range(2):  # untangling, then optimisation of the worst elements (never more
            X, unt2 = _untangle(X, t.elements, pr, p)  # inverted ones), twice at most
            if unt2["n_inverted_after"] == 0:
                break
            X = optimize_quality(X, t.elements, topo, pr, target=p.optimize_target,
                                 n_iter=max(1, p.optimize_iterations // 3))
            if _n_inverted(X, t.elements) == 0:
                break
            if k == 0:  # second round: the rim nodes of the elements still inverted may leave
                # their rim line for the face they bound (they stay on the target)
                pr, n_rel = _relaxed_rim(proj, X, t.elements)
                unt["rim_nodes_relaxed"] = n_rel
        if FREE_LAST_RESORT and _n_inverted(X, t.elements):
            # last resort: the nodes of the elements still inverted leave their target parts
            # (free, as interior nodes), then a guarded projection takes them back as far as
            # the elements allow; the distances report how far off they stay
            pr, n_free = _freed_nodes(proj, X, t.elements)
            X, unt3 = _untangle(X, t.elements, pr, p)
            X = project_guarded(X, t.elements, topo, proj)
            unt["nodes_freed"] = n_free
            if unt3["n_inverted_after"] < n_before:
                warnings.append(f"{name}: {n_free} boundary node(s) of inverted elements were "
                                f"let off the target surface to untangle them (last resort); "
                                f"see the distance figures")
        unt["n_inverted_final_pass_before"] = n_before
        unt["n_inverted_final_pass_after"] = _n_inverted(X, t.elements)
    def measured_faces(X):
        """[(quads, Surface)]: the boundary faces and the surfaces the report's mesh -> target
        distance measures them against, at node positions X."""
        if closed_tgt is not None:
            return [(topo.bquads, closed_tgt)]
        if open_sheet:
            dq = topo.faces["deep"]
            if method == "columns":
                dq = dq[cf.deep_covered_quads(X)]
            return [(topo.faces["articular"], tgt), (dq, bsurf)]
        # the whole target (also where the meniscus rim slides on its own face)
        return [(topo.bquads, tgt)]
    from kneeprep.geometry.face_fit_max import _upto as ffm_gate_factor
    # the fine-tuning searches' distance gate (the first optimisation pass keeps the generic
    # one: its cap decides which rounds are kept)
    fine_gate = _fit_gate(t.kind, patellar_closed)
    gopt_info = None
    if gopt_here:  # S10-G: gradient-based, all nodes at once
        X, gopt_info = global_opt.optimize(
            X, t.elements, proj, ar_max=p.max_aspect_ratio, sj_min=p.min_scaled_jacobian,
            sj_p1=p.scaled_jacobian_p1, faces=measured_faces(X), dist_max=p.max_max_distance,
            far_gate=ffm_gate_factor(_fit_gate(t.kind)))
    ffm_info = None
    if p.face_fit_iterations:
        if closed_tgt is None and not open_sheet and rim_cut is not None \
                and rim_cut.get("face_surfaces"):  # meniscus: the moved faces on their own
            fsu = rim_cut["face_surfaces"]
            fs = [(np.concatenate([topo.faces[k] for k in topo.parts if k not in fsu]),
                   tgt.closest)] + [(topo.faces[k], fsu[k].closest) for k in fsu]
        else:
            fs = [(q, srf.closest) for q, srf in measured_faces(X)]
        X = fit_faces(X, t.elements, fs, n_iter=p.face_fit_iterations)
    qfit_info = None
    if p.quality_fit_iterations:  # elements below SJ 0.5 (boundary nodes within a distance cap)
        from kneeprep.geometry import face_fit_max as ffm
        X, qfit_info = ffm.refine_quality_of(X, t.elements, measured_faces(X), p,
                                             upto=fine_gate)
    from kneeprep.geometry import face_fit_max as ffm
    whole = closed_tgt if closed_tgt is not None else tgt  # what the volume is measured on
    vol_whole = signed_volume(whole.v, whole.f)

    def finish(X, ar_fit: bool):
        """The fine-tuning after the quality search: the aspect-ratio search (``ar_fit``), the
        worst-sample refinement, the final optimisation pass and, on the closed patellar path,
        the volume offset.  Returns (X, {report key: info})."""
        out = dict(aspect_fit=None, max_fit=None, global_opt_final=None, volume_offset=None)
        if ar_fit:  # elements above the AR limit (S9-H1)
            X, out["aspect_fit"] = ffm.refine_aspect_of(X, t.elements, measured_faces(X), p,
                                                        upto=fine_gate)
        if p.max_fit_iterations:  # worst samples: features narrower than an element
            X, out["max_fit"] = ffm.refine_max_distance_of(X, t.elements, measured_faces(X), p,
                                                           upto=fine_gate,
                                                           meniscus=t.kind == "meniscus")
        if gopt_here and global_opt.FINAL_PASS:  # again at the end, the boundary no farther off
            def polish(Y):  # the face fit and the worst-sample refinement again on a round
                if p.face_fit_iterations:
                    Y = fit_faces(Y, t.elements,
                                  [(q, srf.closest) for q, srf in measured_faces(Y)],
                                  n_iter=p.face_fit_iterations)
                if p.max_fit_iterations:
                    Y, _ = ffm.refine_max_distance_of(Y, t.elements, measured_faces(Y), p,
                                                      upto=fine_gate)
                return Y
            X, out["global_opt_final"] = global_opt.optimize(
                X, t.elements, proj, ar_max=p.max_aspect_ratio, sj_min=p.min_scaled_jacobian,
                sj_p1=p.scaled_jacobian_p1, faces=measured_faces(X),
                dist_max=p.max_max_distance, far_gate=global_opt.FINAL_GATE,
                dist_slack=global_opt.FINAL_SLACK, volume_target=vol_whole,
                volume_error=p.max_volume_error, only_if_unmet=True,
                polish=polish if global_opt.FINAL_POLISH else None,
                distance_as_target=global_opt.FINAL_ON_DISTANCE)
        if patellar_closed and closed_patellar.VOLUME_OFFSET_CAP > 0:  # S12-V
            from kneeprep.geometry.volume_offset import offset_to_volume
            X, out["volume_offset"] = offset_to_volume(X, t.elements, measured_faces(X),
                                                       vol_whole, p,
                                                       closed_patellar.VOLUME_OFFSET_CAP)
        return X, out

    finish_variants = None
    if patellar_closed and closed_patellar.FINISH_AR_FIT:  # S13-A: the better of two finishes
        from kneeprep.geometry.volume_offset import targets_unmet
        X, fin, finish_variants = closed_patellar.best_finish(
            finish, X, closed_patellar.FINISH_AR_FIT,
            lambda Y: targets_unmet(Y, t.elements, measured_faces(Y), p, vol_whole)[0])
    else:
        X, fin = finish(X, _aspect_fit_applies(t.kind))
    ar_fit_info, ffm_info = fin["aspect_fit"], fin["max_fit"]
    gopt_final, vol_offset_info = fin["global_opt_final"], fin["volume_offset"]
    times["smooth_s"] = time.perf_counter() - t4b
    # ---- report
    t5 = time.perf_counter()
    q = hex_metrics(X, t.elements)
    sjv = q["scaled_jacobian"]
    deep_mask = cf.deep_covered_quads(X) if (method == "columns" and open_sheet) else None
    if closed_tgt is not None:  # cut closed target: measured against the whole closed surface
        dist = boundary_distances(X, topo, closed_tgt, None, False)
        dist["closed_target_cut"] = dict(sheet_faces=int(len(tgt.f)), deep_faces=int(len(bsurf.f)),
                                         deep_faces_extrapolated=int((~deep_mask).sum()))
    else:
        dist = boundary_distances(X, topo, tgt, bsurf, open_sheet, deep_mask=deep_mask)
    if deep_mask is not None and not deep_mask.all() and closed_tgt is None:
        cov_t = sheet_coverage(tgt, bsurf, tgt.centroid)[0]
        tri_a = 0.5 * np.linalg.norm(face_normals(tgt.v, tgt.f, unit=False), axis=1)
        frac = float(tri_a[~cov_t].sum() / tri_a.sum())
        dist["deep_faces_extrapolated"] = int((~deep_mask).sum())
        dist["sheet_area_fraction_without_bone"] = frac
        warnings.append(f"{name}: {100 * frac:.1f} % of the articular sheet has no bone under "
                        f"it (the bone sheet ends); the deep face of {int((~deep_mask).sum())} "
                        f"elements there follows the thickness extended from where the bone "
                        f"is (not measured against the bone)")
    vol_mesh = float(q["volume"].sum())
    if closed_tgt is None and open_sheet:
        vol_tgt = sheet_volume(tgt, bsurf, snap_covered=SHEET_DEEP_SNAP and t.kind == "sheet")
    else:  # a closed surface: the cut target's whole surface, or the target itself
        vol_tgt = vol_whole
    n_inv = int((q["jacobian"] <= 0).sum())
    quality = dict(
        n_elements=int(len(t.elements)), n_nodes=int(len(X)),
        n_inverted=n_inv,
        scaled_jacobian_min=float(sjv.min()), scaled_jacobian_p1=float(np.quantile(sjv, 0.01)),
        fraction_scaled_jacobian_ge_0_5=float((sjv >= 0.5).mean()),
        aspect_ratio_max=float(q["aspect_ratio"].max()),
        aspect_ratio_p99=float(np.quantile(q["aspect_ratio"], 0.99)))
    checks = target_checks(n_inv, quality["scaled_jacobian_min"], quality["scaled_jacobian_p1"],
                           quality["aspect_ratio_max"], dist["mesh_to_target"]["mean"],
                           dist["mesh_to_target"]["max"], vol_mesh / vol_tgt - 1, p)
    if n_inv:
        warnings.append(f"{name}: {n_inv} INVERTED element(s) (non-positive corner Jacobian), "
                        f"e.g. element {int(np.flatnonzero(q['jacobian'] <= 0)[0])}")
    for k, ok in checks.items():
        if not ok and k != "positive_jacobian":
            warnings.append(f"{name}: quality/fit target '{k}' not met")
    if repair is not None:
        from kneeprep.geometry.repair import against_original
        repair.info.update(against_original(X, topo.bquads, repair, tgt, vol_mesh, p))
    times["report_s"] = time.perf_counter() - t5
    times["total_s"] = time.perf_counter() - t0
    quality["untangle"] = unt
    report = dict(structure=name, template=t.name, open_template=open_tpl, method=method,
                  template_side=template.side,
                  mirrored=mirrored, kind=t.kind, target_open_sheet=open_sheet,
                  closed_target_cut=closed_tgt is not None,
                  target_faces=int(len(tgt.f)), bone_used=bsurf is not None,
                  target_part_area_mm2=part_area, alignment=align_info,
                  sheet_map=getattr(cf, "map_info", None) if method == "columns" else None,
                  holes_capped=dict(getattr(cf, "holes_capped", {})) if method == "columns"
                  else {},
                  target_repair=repair.info if repair is not None else None,
                  rim_line=cf.rim_report(X) if method == "columns" else None,
                  open_plate_relax=getattr(cf, "relax_info", None) if method == "columns"
                  else None,
                  closed_plate_relax=getattr(cf, "closed_relax_info", None)
                  if method == "columns" else None,
                  closed_patellar=patellar_info if method == "columns" else None,
                  laplace_columns=None if laplace_info is None else dict(
                      laplace_info, **cf.laplace.get("info", {})),
                  meniscus_horn=horn_info,
                  meniscus_rim={k: v for k, v in rim_cut.items() if k in (
                      "h_rim_mm", "stations_moved", "stations_guarded_back")}
                  if rim_cut is not None else None,
                  max_fit=ffm_info,
                  quality_fit=qfit_info,
                  aspect_fit=ar_fit_info,
                  global_opt=gopt_info, global_opt_final=gopt_final,
                  volume_offset=vol_offset_info,
                  finish_variants=finish_variants,
                  quality=quality,
                  distance_mm=dist, volume_mesh_mm3=vol_mesh, volume_target_mm3=vol_tgt,
                  volume_error=vol_mesh / vol_tgt - 1, checks=checks,
                  all_checks_pass=bool(all(checks.values())), warnings=warnings,
                  timings_s=times)
    axes = _morphed_axes(t, X)
    return MorphResult(X, t.elements.copy(), axes, {k: v.copy() for k, v in t.node_sets.items()},
                       {k: v.copy() for k, v in t.element_sets.items()},
                       {k: v.copy() for k, v in t.surfaces.items()}, report)


def _closed_opt_ar_scale() -> float:
    from kneeprep.geometry.closed_femoral import CLOSED_OPT_AR_SCALE
    return CLOSED_OPT_AR_SCALE


def _morphed_axes(t: HexTemplate, X: np.ndarray) -> np.ndarray:
    """Local axes carried through the morph: each element's template axes mapped by the
    element-centre Jacobian, re-orthonormalised keeping axis 3 (fibre) first."""
    x0 = t.nodes[t.elements]; x1 = X[t.elements]
    # principal-direction vectors of the element in the template and morphed configurations
    def dirs(x):
        e1 = (x[:, [1, 2, 5, 6]] - x[:, [0, 3, 4, 7]]).sum(1)
        e2 = (x[:, [3, 2, 6, 7]] - x[:, [0, 1, 5, 4]]).sum(1)
        e3 = (x[:, 4:] - x[:, :4]).sum(1)
        return np.stack([e1, e2, e3], 2)  # columns
    J0 = dirs(x0); J1 = dirs(x1)
    F = J1 @ np.linalg.inv(J0)
    a3 = np.einsum("mij,mj->mi", F, t.element_axes[:, 2])
    a2 = np.einsum("mij,mj->mi", F, t.element_axes[:, 1])
    a3 /= np.linalg.norm(a3, axis=1, keepdims=True)
    a2 = a2 - (a2 * a3).sum(1, keepdims=True) * a3
    a2 /= np.linalg.norm(a2, axis=1, keepdims=True)
    a1 = np.cross(a2, a3)
    return np.stack([a1, a2, a3], axis=1)


# =========================================================================== column fit
#: Holes of a closed plate target's articular / deep part with a perimeter up to this many
#: median element edges are capped for the column fit (the mesh bridges them); larger ones are
#: followed.  pyMSKT lateral tibial cartilage (7 holes, perimeters 3.3-5.2 mm): min scaled
#: Jacobian 0.298 -> 0.314, 1st percentile 0.454 -> 0.503; patellar 0.013 / 0.038 -> 0.026 /
#: 0.076 (4 x: fewer holes capped, less gain; unlimited: the caps over 16-42 mm holes put the
#: mean distance over 0.1 mm).  Not for the femoral sheet (1st percentile 0.041 -> 0.027).
HOLE_PERIMETER_H = 8.0
#: closed_plate_relax: largest tilt [deg] of a face of the cut-out articular / deep part (1.5 mm
#: or more inside its rim) from the part's mean normal for which it is laid out as a height
#: field (as the open plates: 85).  The label-map patellar parts have faces turned over
#: (pyMSKT articular 78.7 / 176.4 deg without / with the tunnel repair, deep 91.8 / 167.0;
#: sample build 165.7 / 171.1 and 78.1 / 176.4), so 85 refuses most; measured with 180:
#: 2-42 inverted elements (docs/meshing.md, session 6 closed patellar cartilage)
CLOSED_RELAX_FOLD_TILT = 85.0
#: Closed plates: the deep rim nodes start at the deep rim line's closest points to their top
#: rim nodes and are held there during the deep face's sliding (instead of the 1-D chain
#: smoothing along the raw deep rim line).  Off: pyMSKT / sample patellar 5 / 4 unmet as
#: before, volume -4.0 -> -5.3 % / -0.1 -> -0.9 % (with the tunnel repair -7.8 -> -9.3 % /
#: -6.2 -> -6.4 %); the deep rim line's hump at the lateral lobe still gets no rim node
CLOSED_DEEP_RIM_UNDER = False
#: Closed plates: as CLOSED_DEEP_RIM_UNDER at the fit, and afterwards each deep rim node stays
#: the deep rim line's closest point to its top rim node (re-projected when the top node moves,
#: as under an open sheet), so the rim columns cannot lean along the rim.  Off: pyMSKT 5 unmet
#: as before (-4.5 %), the sample patellar cartilage 2 inverted (1 with close_tunnels)
CLOSED_DEEP_RIM_COUPLED = False
PIN_CORNERS = True
#: Open sheets: a column whose top node has no bone under it ends on the sheet's own deep
#: surface (sheet_deep_points: the sheet moved down its vertex normals by the thickness
#: extended over the sheet), the surface the target volume is measured to.  Before (False):
#: the thickness extended over the template face from the covered columns, down the smoothed
#: articular normal; lenhart2015 femoral cartilage: those columns were 0.34 mm thicker on
#: average than the reference there (1202 against 743 mm^3 over the 12.7 % of the sheet with
#: no bone under it: most of the +2.5 % volume error).  Femoral sheet template only.
SHEET_DEEP_EXTENSION = True
#: Femoral sheet: the rim sliver left out (thinner than rim_thickness) is judged by the thickness
#: down to the sheet's deep surface (sheet_deep_points), not by the distance to the closest bone
#: point: past the end of a bone sheet that distance is to the bone's edge, which cut false thin
#: bays into the lenhart2015 sheet (upper trochlea, medial and lateral, and a hole in the groove).
SHEET_TRIM_DEEP = True
SHEET_COLUMNS_FOLLOW = True
SHEET_RIM_BLEND = 0.0
SHEET_CORNER_ANCHORS = False
#: Femoral sheet: the local optimisation scores min(SJ, SHEET_OPT_AR_SCALE / AR,
#: SHEET_OPT_LEN_CAP x median edge / longest edge) (plates and menisci: min(SJ, 5 / AR)): the
#: aspect-ratio target is out of reach at the sheet's thin rim anyway, so the optimiser is let
#: trade aspect ratio for scaled Jacobian, but not stretch cells (their chord sag).  lenhart2015
#: femoral: min SJ 0.223 -> 0.335, 1st percentile 0.345 -> 0.506, max distance 0.50 -> 0.61 mm
#: (see docs/meshing.md, session 4, for the neighbourhood of these values).
#: Session 7 (S7-H2): 4.5 for the open sheet, so elements above AR 4.5 / optimize_target
#: (8.2) are worked on: with the thin rim above (rim columns >= 0.57 mm) AR <= 10 is in reach
#: (10: AR 12-14 left; 5.0: 10.1-11.2 on 2 of 3 noisy runs).  Closed targets of the sheet
#: template use closed_femoral.CLOSED_OPT_AR_SCALE.
SHEET_OPT_AR_SCALE = 4.5
SHEET_OPT_LEN_CAP = 1.5
#: ... and runs this many times ``optimize_iterations`` sweeps (lenhart2015 femoral with 2 x
#: 12: min SJ 0.335 -> 0.417, 1st percentile 0.506 -> 0.534, and >= 0.505 for length caps
#: 1.4-2 h: the 1st percentile target no longer hangs on the cap).
SHEET_OPT_SWEEPS_FACTOR = 2
#: Open femoral sheet (disk map): the rim correspondence's spacing ratio (sheet loop length per
#: template rim length) is smoothed over this many rim segments (Gaussian sigma;
#: param2d.smooth_density; 0 = off), so anchors that crowd do not bunch rim nodes next to
#: stretched ones; and the face's disk positions are re-solved this many times with the
#: sheet's metric (param2d.metric_relax; 0 = off), so the face's 3D edge lengths are even
#: where the harmonic maps of the sheet and the template crowd differently (condyle lobes,
#: trochlea).  lenhart2015 femoral (docs/meshing.md, session 5): articular quads with an edge
#: > 4 mm after the fit 145 -> 46, with an edge < 0.7 mm 118 -> 17.
SHEET_RIM_DENSITY_SIGMA = 4.0
SHEET_METRIC_ITERATIONS = 3
#: Open femoral sheet: the rim correspondence spaces the rim nodes between anchors (and blends,
#: smooths) by the undeformed template's rim arc length (param2d.rim_correspondence rim_ref),
#: not by the registered rim's, whose squeezes (the template's trochlear end pressed onto the
#: narrower sheet top: 0.45 mm spacings against 2.1 in the template) were carried over.
SHEET_RIM_TEMPLATE_SPACING = True
#: Open femoral sheet: in the guarded smoothing the articular face nodes next to the rim also
#: average their rim neighbours (:func:`_sheet_smoothing_operators`).  Without it the 20 sweeps
#: pull the first face row away from the rim (lenhart2015: articular quads with an edge > 4 mm
#: 46 -> 192 over the smoothing, with the metric re-solve; 46 -> 30 with this).  Closed
#: targets of the sheet template keep the shared operators.
SHEET_SMOOTH_RIM_SEEN = True
#: Open femoral sheet: where the bone is under a sheet vertex but its normal ray misses it, the
#: extended-thickness deep point (mesh and reference volume alike) is moved onto the bone
#: (sheet_deep_points(snap_covered)); lenhart2015: 138 of 5371 covered vertices, whose extended
#: deep points lay 0.36 mm (median; max 1.35 mm) off the bone, under measured deep quads.
SHEET_DEEP_SNAP = True
#: Open femoral sheet: a column whose top node has the bone under it ends on the bone (the
#: sheet's deep-surface point under it moved to its closest bone point, _ColumnFit._deep_of_top):
#: at the edge of the covered part the deep surface is interpolated from extended-thickness
#: vertices (lenhart2015: a measured deep corner 1.0-1.3 mm off the bone at the posterior
#: lateral condyle, the maximum distance of most variants tried).
SHEET_DEEP_ON_BONE = True
#: Open femoral sheet, the thin rim (session 7, S7-H2; docs/meshing.md "Session 7: lenhart2015
#: femoral sheet"; lenhart2015 femoral AR 16.7 -> 9.9, volume -1.1 -> -1.85 %, 1e-3 mm noise
#: seeds 0-3, 6: every target met):
#: - after the density smoothing, every gap between consecutive rim nodes on the sheet's
#:   boundary loop is limited to SHEET_RIM_GAP_CAP mean gaps (param2d.cap_gaps; 0 = off): the
#:   anchors skip the lateral trochlear rim, whose rim cells were 3.8-4.8 mm long;
SHEET_RIM_GAP_CAP = 1.3
#: - thin spots inside the sheet dropped by the trim (not connected to the sheet's boundary)
#:   are kept (:func:`_restore_inner_spots`): left out they were a hole (27 mm around, the
#:   trochlear groove) that the face nodes could not cross, cells 4.3 mm long over it;
SHEET_TRIM_KEEP_HOLES = True
#: - faces touching a boundary vertex thinner than SHEET_TRIM_VERTEX x rim_thickness are
#:   peeled off until none is left (:func:`_peel_thin_rim`; 0 = off): the trim by the
#:   triangles' mean thickness left rim columns of 0.38-0.5 mm (0.2-0.25 mm layers);
SHEET_TRIM_VERTEX = 0.95
#: - the trimmed boundary (a zigzag of the target's 1-2 mm triangle edges, turns of 100-140
#:   deg) loses its notches and ears (:func:`_smooth_rim_faces`): rim nodes in the notches made
#:   concave rim quads, inverted after the fit, and the untangling slid their rim nodes 2 mm
#:   along the rim (rim edges 4.5 mm next to 0.2 mm ones);
SHEET_TRIM_CLEAN = True
#: - in the metric re-solve the edges of the SHEET_METRIC_RIM_ROWS cell rows along the rim
#:   weigh SHEET_METRIC_RIM_WEIGHT x (param2d.map_face_onto_sheet rim_band; weight 1 = off):
#:   the ring was stretched across to 3.5-3.8 mm at the lateral trochlear rim.
SHEET_METRIC_RIM_ROWS = 2
SHEET_METRIC_RIM_WEIGHT = 2.0


def _restore_inner_spots(s: Surface, keep: np.ndarray) -> np.ndarray:
    """Face mask (m,) bool: ``keep`` (m,) with every connected piece of the dropped faces that
    does not reach the boundary of ``s`` given back (thin spots inside the sheet are not rim
    slivers: left out, they are holes the face nodes cannot slide across)."""
    import scipy.sparse.csgraph as cg
    drop = np.flatnonzero(~keep)
    if not len(drop):
        return keep
    _, fa, fb = _face_edges(s.f)
    both = ~keep[fa] & ~keep[fb]
    pos = -np.ones(len(s.f), np.int64); pos[drop] = np.arange(len(drop))
    g = sp.coo_matrix((np.ones(int(both.sum())), (pos[fa[both]], pos[fb[both]])),
                      shape=(len(drop),) * 2)
    _, lab = cg.connected_components(g, directed=False)
    bnd = np.zeros(len(s.v), bool); bnd[s.boundary_edges().ravel()] = True
    reach = np.zeros(lab.max() + 1, bool)
    reach[lab[bnd[s.f[drop]].any(1)]] = True
    out = keep.copy(); out[drop[~reach[lab]]] = True
    return out


def _smooth_rim_faces(s: Surface, keep: np.ndarray, n_iter: int = 20) -> np.ndarray:
    """Face mask (m,) bool: the boundary of the kept part of ``s`` (``keep`` (m,)) made less
    jagged without new vertices: dropped faces with two edges on kept faces (notches) are given
    back and kept faces with two boundary edges (ears) dropped, until neither is left (at most
    ``n_iter`` rounds).  Every vertex of the result was a vertex of the kept part, and every
    new boundary vertex was one already, so a rim that was at least so thick stays so."""
    _, fa, fb = _face_edges(s.f)
    keep = keep.copy()
    n = len(s.f)
    for _ in range(n_iter):
        nb_kept = np.bincount(np.r_[fa[keep[fb]], fb[keep[fa]]], minlength=n)
        vk = np.zeros(len(s.v), bool); vk[s.f[keep].ravel()] = True
        notch = ~keep & (nb_kept >= 2) & vk[s.f].all(1)
        keep[notch] = True
        nb_kept = np.bincount(np.r_[fa[keep[fb]], fb[keep[fa]]], minlength=n)
        ear = keep & (nb_kept <= 1)
        if not notch.any() and not ear.any():
            break
        keep[ear] = False
    return keep


def _peel_thin_rim(s: Surface, keep: np.ndarray, th_v: np.ndarray, t_min: float,
                   n_iter: int = 20) -> np.ndarray:
    """Face mask (m,) bool: ``keep`` (m,) with the faces that touch a boundary vertex of the kept
    part thinner than ``t_min`` (vertex thickness ``th_v`` (n,) mm) dropped, repeated until the
    kept part's boundary vertices are all at least ``t_min`` thick (at most ``n_iter`` rounds),
    so a rim column standing on the boundary keeps that height."""
    keep = keep.copy()
    for _ in range(n_iter):
        f = s.f[keep]
        e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
        u, c = np.unique(e, axis=0, return_counts=True)
        bv = np.unique(u[c == 1])
        thin = bv[th_v[bv] < t_min]
        if not len(thin):
            break
        mark = np.zeros(len(s.v), bool); mark[thin] = True
        keep &= ~mark[s.f].any(1)
    return keep


def _sheet_smoothing_operators(topo: _Topo, proj: _Projector):
    """The smoothing operators of :func:`_smoothing_operators`, except that the articular face
    nodes next to the rim also average their rim neighbours (there they see only face nodes, so
    every sweep pulls the first row of face nodes away from the rim and stretches the rim row
    of cells across)."""
    M, movable = _smoothing_operators(topo, proj)
    g = proj.groups
    if "top" not in g or "top_rim" not in g:
        return M, movable
    n = topo.n
    is_top = np.zeros(n, bool); is_top[g["top"][0]] = True
    is_rim = np.zeros(n, bool); is_rim[g["top_rim"][0]] = True
    be = topo.bedges
    rows, cols = [], []
    for a, b in ((be[:, 0], be[:, 1]), (be[:, 1], be[:, 0])):
        m = is_top[a] & is_rim[b]
        rows.append(a[m]); cols.append(b[m])
    rows = np.concatenate(rows); cols = np.concatenate(cols)
    if not len(rows):
        return M, movable
    # rebuild the rows of those face nodes: uniform weights over their face + rim neighbours
    A = (M != 0).astype(float).tolil()
    for r, c in zip(rows, cols):
        A[r, c] = 1.0
    A = A.tocsr()
    wsum = np.asarray(A.sum(1)).ravel()
    inv = np.where(wsum > 0, 1.0 / np.maximum(wsum, 1e-300), 0.0)
    return sp.diags(inv) @ A, movable


def _sheet_deep_at(sheet: Surface, deep: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Points (k, 3) of the deep surface (the sheet's triangles over ``deep`` (nv, 3)) under the
    points p (k, 3): the closest sheet point's barycentric coordinates applied to the deep
    vertices."""
    q, _, fi = sheet.closest(p)
    a, b, c = (sheet.v[sheet.f[fi, k]] for k in range(3))
    lam = _barycentric(q, a, b, c)
    return np.einsum("pk,pkd->pd", lam, deep[sheet.f[fi]])


def _barycentric(q, a, b, c):
    """(k, 3) barycentric coordinates of points q in triangles (a, b, c) (each (k, 3)),
    clamped to the triangle."""
    v0, v1, v2 = b - a, c - a, q - a
    d00 = (v0 * v0).sum(1); d01 = (v0 * v1).sum(1); d11 = (v1 * v1).sum(1)
    d20 = (v2 * v0).sum(1); d21 = (v2 * v1).sum(1)
    den = np.where(np.abs(d00 * d11 - d01 ** 2) > 1e-300, d00 * d11 - d01 ** 2, 1e-300)
    l1 = (d11 * d20 - d01 * d21) / den; l2 = (d00 * d21 - d01 * d20) / den
    lam = np.clip(np.column_stack([1 - l1 - l2, l1, l2]), 0.0, None)
    return lam / np.maximum(lam.sum(1, keepdims=True), 1e-300)


#: A closed target of the femoral sheet template (a label map's cartilage) is cut into its
#: articular part (the sheet) and its deep part (in place of the bone) and then meshed like an
#: open articular sheet (disk map; every column ends on the sheet's deep surface, which is the
#: deep part where the sheet's normals meet it), the face fit against the whole closed target;
#: distances and volume are measured against the closed target.  Off: pyMSKT femoral min SJ
#: 0.000 -> 0.100, 1st percentile 0.041 -> 0.158, AR 215 -> 43, but max distance 3.33 -> 3.35 mm
#: (the mesh bridges the bay inside the target's trochlear hook), mean distance 0.070 -> 0.094
#: mm, volume -0.1 -> -0.3 %: the same four targets missed (docs/meshing.md, session 4).
CLOSED_SHEET_CUT = False


def _clean_sheet(s: Surface, n_iter: int = 10) -> Surface:
    """The largest edge-connected piece of a triangle sheet without bow-tie vertices (a vertex
    on more than two boundary edges, where two parts of a label map's face touch at a point):
    faces at such vertices are dropped (few) until none is left."""
    for _ in range(n_iter):
        s = _largest_piece(s)
        be = s.boundary_edges()
        deg = np.bincount(be.ravel(), minlength=len(s.v))
        bad = deg > 2
        if not bad.any():
            break
        s = s.subset(~bad[s.f].any(1))
    return s


#: Femoral sheet: the part of the (trimmed) articular sheet the top face is mapped onto is its
#: morphological opening with this radius [mm] (0 = off): peninsulas narrower than 2 x radius
#: (a label map's hooks and tongues at the trochlea) are left out, bays are kept, so the
#: structured rim follows a smoother outline.
SHEET_OPENING_RADIUS = 0.0


def sheet_opening(s: Surface, radius: float) -> Surface:
    """Morphological opening of a triangle sheet (faces by centroid, Euclidean distances): the
    faces within ``radius`` [mm] of a face at least ``radius`` from the sheet's boundary; the
    largest clean piece of it (:func:`_clean_sheet`).  Returns the sheet unchanged when the
    opening would keep less than half of its faces."""
    if radius <= 0:
        return s
    be = s.boundary_edges()
    rim = Polyline(s.v[be[:, 0]], s.v[be[:, 1]])
    d = rim.closest(s.centroid)[1]
    core = d >= radius
    if core.sum() < 0.5 * len(s.f):
        return s
    dk = cKDTree(s.centroid[core]).query(s.centroid, distance_upper_bound=radius * 1.0001)[0]
    keep = np.isfinite(dk)
    out = _clean_sheet(s.subset(keep))
    return out if len(out.f) >= 0.5 * len(s.f) else s


def cut_closed_sheet(tgt: Surface, face_lab: np.ndarray, parts) -> tuple[Surface, Surface]:
    """The articular sheet and the deep surface of a closed cartilage target whose faces are
    labelled (``face_lab`` (m,) index into ``parts``: articular / deep / side): the articular
    faces' largest clean piece (:func:`_clean_sheet`) and the deep faces' largest piece.
    Raises MeshError when either is too small (fewer than 20 faces)."""
    ia, idp = parts.index("articular"), parts.index("deep")
    if (face_lab == ia).sum() < 20 or (face_lab == idp).sum() < 20:
        raise MeshError("closed sheet target: articular or deep part not found (fewer than 20 "
                        "faces)")
    sheet = _clean_sheet(tgt.subset(face_lab == ia))
    deep = _largest_piece(tgt.subset(face_lab == idp))
    if len(sheet.f) < 20:
        raise MeshError("closed sheet target: the articular part has no clean piece")
    return sheet, deep
TOP_BOTTOM = {"plate": ("articular", "deep"), "sheet": ("articular", "deep"),
              "meniscus": ("superior", "inferior")}


def template_columns(elements: np.ndarray, n_nodes: int) -> np.ndarray:
    """Node columns (n_col, n_layers + 1) from the bottom face (element nodes 0-3) to the top
    face (nodes 4-7) of a layered template."""
    up = -np.ones(n_nodes, np.int64)
    for i in range(4):
        up[elements[:, i]] = elements[:, i + 4]
    has_below = np.zeros(n_nodes, bool); has_below[up[up >= 0]] = True
    start = np.flatnonzero((up >= 0) & ~has_below)
    cols = [start]
    while True:
        nxt = up[cols[-1]]
        if (nxt < 0).all():
            break
        if (nxt < 0).any():
            raise MeshError("template is not layered: columns of unequal height")
        cols.append(nxt)
    return np.stack(cols, axis=1)


class _ColumnFit:
    """Places a layered template on the target: top face projected and smoothed on the target's
    top part (its rim on the top part's boundary), bottom nodes at the closest bottom-part point
    below each top node, inner layers by linear interpolation, side nodes on the side parts."""

    def __init__(self, t: HexTemplate, topo: _Topo, tgt: Surface, face_lab, bone, open_sheet,
                 rim_thickness: float = 0.0, hole_perimeter: float = 0.0,
                 sheet_deep_all: bool = False, rim_follow: dict | None = None,
                 open_relax: dict | None = None,
                 closed_relax: dict | None = None):  # noqa: C901
        self.t = t; self.topo = topo
        self.sheet_deep_all = sheet_deep_all  # open sheets: every column on the sheet's deep surface
        self.rim_loops = {}; self.rim_edges = {}; self.rim_info = None
        top, bot = TOP_BOTTOM[t.kind]
        P = topo.parts
        it, ib = P.index(top), P.index(bot)
        side = [k for k in range(len(P)) if k not in (it, ib)]
        face_lab = face_lab.copy()
        if rim_thickness > 0 and not open_sheet and side:
            # the thin sliver at the rim (top and bottom closer than rim_thickness) is given to
            # the side so every rim column keeps a usable height
            mt, mb = face_lab == it, face_lab == ib
            if mt.any() and mb.any():
                dt = tgt.subset(mb).closest(tgt.centroid[mt])[1]
                db = tgt.subset(mt).closest(tgt.centroid[mb])[1]
                ft = np.flatnonzero(mt)[dt < rim_thickness]
                fb = np.flatnonzero(mb)[db < rim_thickness]
                face_lab = smooth_labels(tgt.f, face_lab, 2)
                face_lab[ft] = side[0]; face_lab[fb] = side[0]
        self.face_lab = face_lab
        self.project_side = t.kind == "meniscus"
        self.cols = template_columns(t.elements, len(t.nodes))
        mem = topo.member
        T = self.cols[:, -1]
        self.rim_col = mem[T][:, side].any(1)
        # top-face adjacency (edges of top quads)
        tq = topo.faces[top]
        e = np.concatenate([tq[:, [0, 1]], tq[:, [1, 2]], tq[:, [2, 3]], tq[:, [3, 0]]])
        e = np.unique(np.sort(e, axis=1), axis=0)
        pos = -np.ones(topo.n, np.int64); pos[T] = np.arange(len(T))
        a, b = pos[e[:, 0]], pos[e[:, 1]]
        rim = self.rim_col
        # interior top nodes average all top neighbours; rim nodes only rim neighbours
        rows = np.r_[a, b]; cols_ = np.r_[b, a]
        keep = ~rim[rows] | (rim[rows] & rim[cols_])
        self.A_top = sp.csr_matrix((np.ones(len(rows)), (rows, cols_)), shape=(len(T),) * 2)
        # weights 1 / template edge length: the average reproduces a template node between
        # collinear neighbours, so the smoothing keeps the template's grading
        wt = _template_weights(topo, T[rows], T[cols_])
        M = sp.csr_matrix((wt[keep], (rows[keep], cols_[keep])), shape=(len(T),) * 2)
        cnt = np.asarray(M.sum(1)).ravel()
        self.M = sp.diags(np.where(cnt > 0, 1.0 / np.maximum(cnt, 1e-300), 0.0)) @ M
        # convex corners of the top face (in one top quad only) stay where they were projected
        nq = np.bincount(pos[tq.ravel()], minlength=len(T))
        self.pinned = rim & (nq == 1) & PIN_CORNERS
        self.top_surf = tgt.subset(face_lab == it) if (face_lab == it).any() else tgt
        if open_sheet:
            # the femoral sheet only (the open plates keep the extension over the template face:
            # lenhart2015 medial tibial min SJ 0.303 -> 0.082 with the sheet's own deep surface)
            use = SHEET_DEEP_EXTENSION and t.kind == "sheet"
            self.sheet = tgt if use else None
            self.sheet_deep = sheet_deep_points(tgt, bone, SHEET_DEEP_SNAP)[0] if use else None
            top_s = tgt
            if rim_thickness > 0:
                # leave out the rim sliver thinner than rim_thickness (sheet-to-bone distance;
                # femoral sheet: the thickness down to the sheet's deep surface, see
                # SHEET_TRIM_DEEP)
                if use and SHEET_TRIM_DEEP:
                    th = np.linalg.norm(tgt.v - self.sheet_deep, axis=1)[tgt.f].mean(1)
                else:
                    th = bone.closest(tgt.centroid)[1]
                keep = th >= rim_thickness
                if use and SHEET_TRIM_KEEP_HOLES and keep.sum() > 0.5 * len(keep):
                    keep = _restore_inner_spots(tgt, keep)
                if use and SHEET_TRIM_VERTEX > 0 and keep.sum() > 0.5 * len(keep):
                    keep = _peel_thin_rim(tgt, keep, np.linalg.norm(tgt.v - self.sheet_deep,
                                                                    axis=1),
                                          SHEET_TRIM_VERTEX * rim_thickness)
                if use and SHEET_TRIM_CLEAN and keep.sum() > 0.5 * len(keep):
                    keep = _smooth_rim_faces(tgt, keep)
                if keep.sum() > 0.5 * len(keep):
                    top_s = _largest_piece(tgt.subset(keep))
            if t.kind == "sheet" and SHEET_OPENING_RADIUS > 0:
                top_s = sheet_opening(top_s, SHEET_OPENING_RADIUS)
            self.top_surf = top_s
            be = top_s.boundary_edges()
            self.top_rim = Polyline(top_s.v[be[:, 0]], top_s.v[be[:, 1]])
            self.bot_surf = bone
            self.bot_rim = None
            self.side_surf = None
            if open_relax is not None and t.kind == "plate":  # kneeprep.geometry.plate_relax
                from kneeprep.geometry.plate_relax import setup_open_plate
                setup_open_plate(self, tgt, top_s, tq, pos,
                                 dict(open_relax, rim_thickness=rim_thickness), bone)
        else:
            self.sheet = None
            ee, fa, fb = _face_edges(tgt.f)
            la, lb = face_lab[fa], face_lab[fb]
            sideset = np.isin(la, side), np.isin(lb, side)
            mt = ((la == it) & (sideset[1] | (lb == ib))) | ((lb == it) & (sideset[0] | (la == ib)))
            mb = ((la == ib) & (sideset[1] | (lb == it))) | ((lb == ib) & (sideset[0] | (la == it)))
            if mt.sum() < 3 or mb.sum() < 3:
                raise MeshError(f"{t.name}: could not find the rim of the target's {top}/{bot} "
                                f"faces (target parts not recognised)")
            self.top_rim = Polyline(tgt.v[ee[mt, 0]], tgt.v[ee[mt, 1]])
            self.bot_rim = Polyline(tgt.v[ee[mb, 0]], tgt.v[ee[mb, 1]])
            self.bot_surf = tgt.subset(face_lab == ib)
            # holes inside the top / bottom parts (tunnels through a label map's cartilage, or
            # interior spots thinner than rim_thickness given to the side) are capped: the
            # faces slide across them and the rim is the outer boundary only, so rim nodes are
            # not drawn into a hole and face nodes do not bunch on its edge
            self.holes_capped = {}
            for key, part, mrim in ((("top", it, mt), ("bottom", ib, mb)) if t.kind == "plate"
                                    else ()):
                capped, he, n_holes = part_holes(tgt, face_lab, part, side, hole_perimeter)
                if not n_holes:
                    continue
                self.holes_capped[key] = n_holes
                hk = {(int(a), int(b)) for a, b in he}
                keep = mrim & ~np.array([(int(a), int(b)) in hk for a, b in ee])
                rim_pl = Polyline(tgt.v[ee[keep, 0]], tgt.v[ee[keep, 1]])
                if key == "top":
                    self.top_surf, self.top_rim = capped, rim_pl
                else:
                    self.bot_surf, self.bot_rim = capped, rim_pl
            ms = np.isin(face_lab, side)
            self.side_surf = tgt.subset(ms) if ms.sum() >= 3 else None
            if t.kind == "plate":  # raw rim lines (report); clean rim curves (rim_follow)
                self.rim_edges = {"top": ee[mt], "bottom": ee[mb]}
                self.tgt_v = tgt.v
                if rim_follow is not None:
                    # "auto": only where every hole of the articular / deep part is capped
                    # (tunnels the mesh follows pull the ring between their edges and the rim:
                    # inverted elements on the sample patellar cartilage, docs/meshing.md)
                    n_open = 0
                    if rim_follow.get("mode") == "auto":
                        for key, part in (("top", it), ("bottom", ib)):
                            n_open += (part_holes(tgt, face_lab, part, side)[2]
                                       - self.holes_capped.get(key, 0))
                    if n_open == 0:
                        self._rim_follow(tgt, tq, pos, rim_follow)
                    else:
                        self.rim_info = dict(skipped=f"{n_open} hole(s) of the articular / deep "
                                                     f"faces are followed (not capped)")
                if closed_relax is not None:  # kneeprep.geometry.closed_relax (option, off)
                    from kneeprep.geometry.closed_relax import setup_closed_plate
                    setup_closed_plate(self, tq, pos, closed_relax, closed_relax["faces"])

    def _rim_follow(self, tgt, tq, pos, opts):
        """Clean rim curves of a closed plate (kneeprep.geometry.rimline) become the rim
        projectors; the rim nodes' cyclic order is kept for their placement in fit()."""
        from kneeprep.geometry.param2d import boundary_loop
        from kneeprep.geometry.rimline import plate_rim_loops
        order = pos[boundary_loop(tq, self.topo.X0)]
        if len(order) != self.rim_col.sum() or not self.rim_col[order].all():
            self.rim_info = dict(skipped="rim columns are not the top face's boundary loop")
            return  # keep the sliding
        self.rim_order = order
        self.rim_n_even = int(opts.get("n_even", 0))
        # deep rim nodes: the correspondence of the top rim nodes' closest deep points only, so
        # each rim column stays under its top node (evening the deep loop apart from the top
        # one leans the columns)
        self.rim_n_even_bottom = int(opts.get("n_even_bottom", 0))
        faces = ("top", "bottom") if opts.get("deep") else ("top",)
        try:
            self.rim_loops, info = plate_rim_loops(tgt, {k: self.rim_edges[k] for k in faces},
                                                   opts["neck"], opts["sigma"])
        except ValueError as e:  # no usable rim curve (e.g. collapsed by the neck cuts)
            self.rim_loops = {}
            self.rim_info = dict(skipped=f"no rim curve: {e}")
            return
        self.top_rim = self.rim_loops.get("top", self.top_rim)
        self.bot_rim = self.rim_loops.get("bottom", self.bot_rim)
        self.rim_info = dict(loops=info)

    def rim_report(self, X) -> dict | None:
        """Raw rim line lengths and the part more than 2 mm from every rim node (closed plates)."""
        if not self.rim_edges:
            return None
        from kneeprep.geometry.rimline import rim_line_report
        rim = self.rim_col
        out = rim_line_report(self.tgt_v, self.rim_edges, {"top": X[self.cols[rim, -1]],
                                                           "bottom": X[self.cols[rim, 0]]})
        if self.rim_info is not None:
            out["rim_follow"] = self.rim_info
        return out

    def _slide(self, P, surf, rim_fn, n_smooth, omega, loop=None, n_even=0):
        """Project a face's nodes (rim nodes onto rim_fn) and smooth them on the surface
        (``loop``: rim nodes placed on that RimLoop in their cyclic order, ``n_even`` sweeps of
        arc-length evening, then held)."""
        rim = self.rim_col
        P = P.copy()
        P[~rim] = surf.closest(P[~rim])[0]
        if loop is not None:
            from kneeprep.geometry.rimline import place_on_loop
            o = self.rim_order
            P[o], _, inf = place_on_loop(P[o], loop, n_even)
            self.rim_info.setdefault("placement", []).append(inf)
            rim_fn = lambda x: (x,)  # noqa: E731  (held: only the face nodes slide)
            move = ~rim
        elif rim_fn is None:  # rim nodes stay where they are
            move = ~rim
            rim_fn = lambda x: (x,)  # noqa: E731
        else:
            P[rim] = rim_fn(P[rim])[0]
            move = ~self.pinned
        rm = rim & move
        for _ in range(4 * n_smooth if rm.any() else 0):  # even out the rim first (a 1D chain: slow diffusion)
            avg = self.M @ P
            P[rm] = rim_fn(P[rm] + 0.5 * (avg[rm] - P[rm]))[0]
        for _ in range(n_smooth):
            avg = self.M @ P
            Q = P.copy()
            Q[move] = P[move] + omega * (avg[move] - P[move])
            Q[~rim] = surf.closest(Q[~rim])[0]
            Q[rim & move] = rim_fn(Q[rim & move])[0]
            P = Q
        return P

    def fit(self, X, n_smooth=40, omega=0.6, sheet_map=False):
        X = X.copy()
        T = self.cols[:, -1]; rim = self.rim_col
        self.map_info = None
        if sheet_map and self.bot_rim is None:
            # open sheet: top face placed by a disk parametrisation of the sheet
            from kneeprep.geometry.param2d import map_face_onto_sheet
            top = TOP_BOTTOM[self.t.kind][0]
            Y, self.map_info = map_face_onto_sheet(
                self.top_surf.v, self.top_surf.f, X, self.topo.faces[top],
                rim_blend=SHEET_RIM_BLEND if self.t.kind == "sheet" else 0.0,
                corner_anchors=SHEET_CORNER_ANCHORS and self.t.kind == "sheet",
                density_sigma=SHEET_RIM_DENSITY_SIGMA if self.t.kind == "sheet" else 0.0,
                metric_iterations=SHEET_METRIC_ITERATIONS if self.t.kind == "sheet" else 0,
                X_ref=self.topo.X0 if (SHEET_RIM_TEMPLATE_SPACING and self.t.kind == "sheet")
                else None,
                gap_cap=SHEET_RIM_GAP_CAP if self.t.kind == "sheet" else 0.0,
                rim_band=(SHEET_METRIC_RIM_ROWS, SHEET_METRIC_RIM_WEIGHT)
                if self.t.kind == "sheet" else None)
            P = Y[T]
        else:
            P = None
            if getattr(self, "closed_relayout", None) is not None:  # closed femoral target
                from kneeprep.geometry.closed_femoral import fit_top_closed
                P = getattr(self, "fit_top_hook", fit_top_closed)(self, X)  # closed_patellar
            if P is None and getattr(self, "relax", None) is not None:  # open plate relaxation
                from kneeprep.geometry.plate_relax import place_open_plate
                P = place_open_plate(self, X)
            if P is None:
                P = self._slide(X[T], self.top_surf, self.top_rim.closest, n_smooth, omega,
                                loop=self.rim_loops.get("top"),
                                n_even=getattr(self, "rim_n_even", 0))
        X[T] = P
        B = self.cols[:, 0]
        # start each bottom node below its top node, then smooth it on the bottom surface
        B0 = self.bot_surf.closest(P)[0]
        self.uncovered = np.zeros(len(T), bool)
        Bp = None
        if self.bot_rim is not None and getattr(self, "laplace", None) is not None:
            from kneeprep.geometry.laplace_columns import fit_bottom as fit_bottom_laplace
            Bp = fit_bottom_laplace(self, X, P)  # deep nodes at the ends of field lines
        if Bp is None and self.bot_rim is not None \
                and getattr(self, "closed_relayout", None) is not None:
            from kneeprep.geometry.closed_femoral import fit_bottom_closed
            Bp = getattr(self, "fit_bottom_hook", fit_bottom_closed)(self, X, P)
        if Bp is None and self.bot_rim is not None:
            if getattr(self, "relax_bottom", None) is not None:  # closed plate: deep re-layout
                from kneeprep.geometry.closed_relax import place_closed_deep
                Bp = place_closed_deep(self, B0)
                if Bp is None:  # refused: the deep part as it was (not the re-layout's region)
                    B0 = self.bot_surf.closest(P)[0]
            if Bp is None and (CLOSED_DEEP_RIM_UNDER or CLOSED_DEEP_RIM_COUPLED) \
                    and self.t.kind == "plate" \
                    and "bottom" not in self.rim_loops:
                # deep rim nodes at the deep rim line's closest points to their top rim nodes,
                # held there while the deep face slides (no 1-D chain smoothing along the line)
                B0 = B0.copy()
                B0[rim] = self.bot_rim.closest(P[rim])[0]
                Bp = self._slide(B0, self.bot_surf, None, max(5, n_smooth // 2), omega)
            if Bp is None:
                Bp = self._slide(B0, self.bot_surf, self.bot_rim.closest, max(5, n_smooth // 2),
                                 omega, loop=self.rim_loops.get("bottom"),
                                 n_even=getattr(self, "rim_n_even_bottom", 0))
        elif Bp is None:  # bone under an open sheet: columns drop onto the bone where there is bone
            Bp = self._deep_open(X, P)
        X[B] = Bp
        nl = self.cols.shape[1] - 1
        for k in range(1, nl):
            X[self.cols[:, k]] = Bp + (k / nl) * (P - Bp)
        if getattr(self, "laplace", None) is not None:
            from kneeprep.geometry.laplace_columns import inner_layers
            inner_layers(self, X, P, Bp)
        if self.side_surf is not None and nl > 1 and self.project_side:
            mid = self.cols[rim, 1:-1].ravel()
            X[mid] = self.side_surf.closest(X[mid])[0]
        self._X_fit = X.copy()
        return X

    def _follow(self) -> bool:
        """Every column's deep node follows its top node (femoral sheet, SHEET_COLUMNS_FOLLOW)."""
        return bool(SHEET_COLUMNS_FOLLOW and getattr(self, "sheet", None) is not None
                    and self.bot_rim is None and self.cols.shape[1] > 2)

    def _deep_of_top(self, P):
        """Deep points (k, 3) under top nodes P (k, 3) of an open femoral sheet: the sheet's deep
        surface (:func:`_sheet_deep_at`); with SHEET_DEEP_ON_BONE, where the bone is under the
        node (:func:`sheet_coverage`) that point moved onto the bone (its closest bone point),
        so a column at the edge of the covered part does not end on a deep triangle
        interpolated from an extended-thickness vertex."""
        D = _sheet_deep_at(self.sheet, self.sheet_deep, P)
        if SHEET_DEEP_ON_BONE:
            cov = sheet_coverage(self.sheet, self.bot_surf, P)[0]
            if cov.any():
                D[cov] = self.bot_surf.closest(D[cov])[0]
        return D

    def deep_covered_quads(self, X=None) -> np.ndarray:
        """(k,) bool per bottom-face quad: all its nodes have the bone under them (their top
        nodes at the fit; when every column follows its top node, at the positions X)."""
        bot = TOP_BOTTOM[self.t.kind][1]
        unc = self.uncovered
        if X is not None and self._follow():
            unc = ~sheet_coverage(self.sheet, self.bot_surf, X[self.cols[:, -1]])[0]
        un = np.zeros(self.topo.n, bool); un[self.cols[unc, 0]] = True
        return ~un[self.topo.faces[bot]].any(1)

    def _deep_open(self, X, P):
        """Bottom nodes under an open sheet: the closest bone point where the bone lies under
        the top node (the closest point is a foot point: the offset is along the bone normal),
        else (the sheet overhangs the end of the bone sheet) the top node moved down its
        articular normal by the thickness extended harmonically from the covered nodes."""
        bone = self.bot_surf
        top = TOP_BOTTOM[self.t.kind][0]
        T = self.cols[:, -1]
        q, d, fi = bone.closest(P)
        Xn = X.copy(); Xn[T] = P
        nn = _node_normals(Xn, self.topo.faces[top], self.topo.n)[T]
        for _ in range(3):  # smoothed normals (pointing away from the bone)
            nn = self.A_top @ nn + nn
            nn /= np.maximum(np.linalg.norm(nn, axis=1, keepdims=True), 1e-300)
        w = P - q
        cosb = np.abs((w * bone.normals[fi]).sum(1)) / np.maximum(np.linalg.norm(w, axis=1),
                                                                    1e-300)
        cov = (d < 1e-6) | (cosb > 0.9)
        self.uncovered = ~cov
        if (self.sheet_deep_all or self._follow()) and self.sheet is not None:
            return self._deep_of_top(P)
        if cov.all():
            return q
        if not cov.any():
            raise MeshError(f"{self.t.name}: the bone surface lies under none of the articular "
                            f"sheet's nodes (wrong bone surface?)")
        if SHEET_DEEP_EXTENSION and self.sheet is not None:
            # the deep point of the sheet under the node (sheet_deep_points: the thickness
            # extended over the sheet from where its normals meet the bone): the same deep
            # surface the target volume (sheet_volume) is measured to
            out = q.copy()
            out[~cov] = _sheet_deep_at(self.sheet, self.sheet_deep, P[~cov])
            return out
        t = _harmonic_extend(self.A_top, d, cov)
        return np.where(cov[:, None], q, P - t[:, None] * nn)

    def projector(self):
        """A projector for :func:`smooth`: top / bottom faces slide on their parts, rims on
        their polylines, side and interior nodes are free (side nodes on the side parts for
        menisci)."""
        rim = self.rim_col
        T = self.cols[:, -1]; B = self.cols[:, 0]
        unc = self.uncovered
        g = {"top": (T[~rim], self.top_surf.closest), "top_rim": (T[rim], self.top_rim.closest),
             "bottom": (B[~rim & ~unc], self.bot_surf.closest)}
        g["bottom_rim"] = (B[rim & ~unc], self.bot_rim.closest if self.bot_rim is not None
                           else self.bot_surf.closest)
        if unc.any():
            # the deep face as fitted (on the bone where the bone is, extrapolated past its
            # end) is one surface: deep nodes slide across the end of the bone sheet instead of
            # bunching on its edge (lenhart2015 femur: min SJ 0.003 -> 0.025, 1st percentile
            # 0.08 -> 0.17 against the bone + a separate extrapolated face)
            bot = TOP_BOTTOM[self.t.kind][1]
            V, F = _quads_to_tris(self._X_fit, self.topo.faces[bot])
            joined = Surface(V, F)
            g["bottom"] = (B[~rim], joined.closest)
            g["bottom_rim"] = (B[rim], joined.closest)
        if self.sheet_deep_all and self.sheet is not None:
            ds_ = Surface(self.sheet_deep, self.sheet.f)
            g["bottom"] = (B[~rim], ds_.closest)
            g["bottom_rim"] = (B[rim], ds_.closest)
        if self.side_surf is not None and self.project_side and self.cols.shape[1] > 2:
            g["side"] = (self.cols[rim, 1:-1].ravel(), self.side_surf.closest)
        pr = _Projector.__new__(_Projector)
        pr.topo = self.topo; pr.groups = g; pr.open_sheet = self.bot_rim is None
        if "side" not in g and self.cols.shape[1] > 2:
            # side nodes stay on the straight line between their rim column's ends
            follow = self._follow()
            rc = self.cols if follow else self.cols[rim]
            nl = rc.shape[1] - 1
            fr = (np.arange(1, nl) / nl)[None, :, None]

            if follow:
                # femoral sheet: every column's deep node is the sheet's deep point under its
                # top node (SHEET_COLUMNS_FOLLOW)
                g.pop("bottom"); g.pop("bottom_rim")
                fns = [(np.arange(len(rc)), lambda x: (self._deep_of_top(x),))]
            elif self.bot_rim is None:
                # open sheet: a rim column's deep node stays under its top node (on the bone,
                # or on the joined deep face past the bone's end), so the side faces do not
                # lean in as the deep rim would shrink under smoothing
                fns = [(np.arange(len(rc)), g.pop("bottom_rim")[1])]
            elif CLOSED_DEEP_RIM_COUPLED and self.t.kind == "plate" \
                    and "bottom" not in self.rim_loops:
                # closed plate: a rim column's deep node is the deep rim line's closest point to
                # its top node, re-projected whenever the top node moves
                fns = [(np.arange(len(rc)), g.pop("bottom_rim")[1])]
            else:
                fns = []

            cache = {}  # the deep node is a function of the top node: re-project moved ones

            def relayer(X, rc=rc, fr=fr, fns=fns, cache=cache):
                for k, (sel, fn) in enumerate(fns):
                    if len(sel):
                        top = X[rc[sel, -1]]
                        if k in cache:
                            old_top, old_bot = cache[k]
                            mv = (top != old_top).any(1)
                            bot = old_bot.copy()
                            if mv.any():
                                bot[mv] = fn(top[mv])[0]
                        else:
                            bot = fn(top)[0]
                        cache[k] = (top.copy(), bot)
                        X[rc[sel, 0]] = bot
                X[rc[:, 1:-1]] = X[rc[:, :1]] + fr * (X[rc[:, -1:]] - X[rc[:, :1]])
                return X
            pr.post = relayer
            pr.coupled = rc
            for k in range(1, nl):
                g[f"side_layer{k}"] = (np.zeros(0, np.int64), None)
            pr.fixed = np.zeros(self.topo.n, bool); pr.fixed[rc.ravel()] = True
        if not hasattr(pr, "fixed"):
            pr.fixed = np.zeros(self.topo.n, bool)
        for idx, _ in g.values():
            pr.fixed[idx] = True
        return pr

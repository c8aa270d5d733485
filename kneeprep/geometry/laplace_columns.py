"""Columns of a closed cartilage plate along the field lines of a harmonic thickness field.

A closed label-map cartilage target has an articular part, a deep (bone-side) part and a side
wall.  The column fit lays out the articular face first; placing each column's deep node by a
second, independent disk map of the deep part (the closed femoral and patellar paths) puts the
deep node of a column 1-3 mm beside its articular node on curved, thick plates (docs/meshing.md,
sessions 7-8), and the rest of the pipeline spends itself straightening the leaning columns.

Here the deep node of a column is where the field line of a harmonic function through its
articular node ends on the deep part.  The function u solves Laplace's equation inside the
target with u = 1 on the articular part, u = 0 on the deep part and no flux through the side
wall (the "Laplace thickness" construction of Jones et al. 2000, Hum Brain Mapp 11:12-32, used
there to measure cortical thickness).  Field lines of u do not cross, so neighbouring columns
stay neighbours; they leave the articular face along its normal where the plate is even and
bend where it is curved or thins; next to the side wall they run along it (no flux), so a
column from a node on the articular rim line ends on the deep rim line: the top and deep rims,
which do not lie over each other on a label map, are joined by the field.

The field is solved by finite differences on a regular voxel grid (spacing ``h``, mm) over the
target's box: inside voxels by ray parity along z, the 7-point Laplacian, Dirichlet values as
ghost values on links that leave the target through the articular or deep part (the part found
from the closest target face of the link's midpoint), links through the side wall dropped.
Field lines are followed by midpoint steps on the trilinear interpolation of the field's
central-difference gradient, from u ~ 1 down to u <= ``stop``; the end is put on the deep part
by its closest point.

Units: mm.  Frame: the target's (whatever frame the surfaces are given in; nothing changes it).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy import ndimage
from scipy.sparse.linalg import cg

#: Developer switch: closed plates (patellar, closed femoral) place deep nodes by field lines.
ENABLED = False
#: The structures it applies to (template names).  The patellar cartilage is left out: its
#: lateral lobe is a flap of the deep part with no articular face over it (u stays ~0.1 in
#: it), which no field line from the articular face enters (sample volume -5 to -7 %).
STRUCTURES = ("femoral_cartilage",)
#: Grid spacing (mm).
GRID_H = 0.2
#: Field-line step as a fraction of the grid spacing.
STEP_FRACTION = 0.3
#: Stop level of the field line (u at the deep end).
STOP_LEVEL = 0.02
#: Rim columns end on the deep rim line (closest point to the field line's end).
RIM_ON_LINE = True
#: Both faces from one layout: the face's nodes laid out on the field's mid-level surface
#: (u = 0.5) by the disk map, each column the field line through its node traced up and down.
MID_LAYOUT = False
#: Disk-map settings of the mid-surface layout (param2d.map_face_onto_sheet).
MID_DENSITY_SIGMA = 4.0
MID_METRIC_ITERATIONS = 3
#: Rim band: the deep nodes of the rim columns stay where the path's own deep layout puts them
#: (the closed femoral deep disk map), those RAMP_FROM edges or more from the rim follow the
#: field lines, linear in between over RAMP_ROWS edges; 0 = every deep node on its field line.
RAMP_ROWS = 0
RAMP_FROM = 1
#: Inner layer nodes at arc-length fractions along the field line (else the chord).
CURVED_LAYERS = False


@dataclass
class HarmonicField:
    """u on a regular grid: ``origin`` (3,) mm of voxel (0, 0, 0)'s centre, spacing ``h`` mm,
    ``inside`` (nx, ny, nz) bool, ``u`` (nx, ny, nz) float32 (extended a few voxels outside,
    0 beyond); ``info`` a report dict."""
    origin: np.ndarray
    h: float
    inside: np.ndarray
    u: np.ndarray
    info: dict

    def _ijk(self, p: np.ndarray) -> np.ndarray:
        return ((np.asarray(p, float) - self.origin) / self.h).T

    def value(self, p: np.ndarray) -> np.ndarray:
        return ndimage.map_coordinates(self.u, self._ijk(p), order=1, mode="nearest")

    def gradient(self, p: np.ndarray) -> np.ndarray:
        """(k, 3) the trilinear interpolation of the grid's central-difference gradient (the
        same as central differences of the trilinear field over one grid step), 1/mm."""
        c = self._ijk(p)
        g = np.empty((c.shape[1], 3))
        for a in range(3):
            e = np.zeros((3, 1)); e[a] = 1.0
            g[:, a] = (ndimage.map_coordinates(self.u, c + e, order=1, mode="nearest")
                       - ndimage.map_coordinates(self.u, c - e, order=1, mode="nearest"))
        return g / (2.0 * self.h)


def inside_mask(v: np.ndarray, f: np.ndarray, origin: np.ndarray, h: float,
                shape: tuple) -> np.ndarray:
    """(nx, ny, nz) bool: voxel centres ``origin + h * (i, j, k)`` inside the closed triangle
    surface (v, f), by the parity of the crossings of a ray along +z through each (i, j) column
    (``repair._inside_grid``).  Columns with an odd number of crossings (a surface not closed
    there) are left outside."""
    from kneeprep.geometry.repair import _inside_grid
    return _inside_grid(v, f, np.asarray(origin, float), float(h), tuple(int(k) for k in shape),
                        even_columns_only=True)


#: Layers of outside voxels the field is extended over (the gradient's stencil and the
#: trilinear cells of points on the surface need two).
EXTEND_LAYERS = 3


def _extend(U: np.ndarray, known: np.ndarray, layers: int) -> np.ndarray:
    """U with the unknown voxels within ``layers`` steps (26-neighbourhood) of the known ones
    set to the value of a known neighbour (face neighbours first, then edge, then corner ones:
    the closest voxel, as a distance transform would pick, within a layer).  Works on the
    voxel lists of the layers (linear indices; the known voxels must lie more than ``layers``
    voxels inside the grid's border)."""
    U = U.copy().ravel(); known = known.copy()
    ny, nz = known.shape[1], known.shape[2]
    offs = sorted(((i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)
                   if (i, j, k) != (0, 0, 0)), key=lambda o: abs(o[0]) + abs(o[1]) + abs(o[2]))
    lin_offs = [o[0] * ny * nz + o[1] * nz + o[2] for o in offs]
    # the known voxels with an unknown neighbour start the front
    front = np.flatnonzero(known & ~ndimage.binary_erosion(known, np.ones((3, 3, 3), bool),
                                                           border_value=1))
    kn = known.ravel()
    for _ in range(layers):
        mark = np.zeros(U.size, bool)
        for o in lin_offs:
            mark[front + o] = True
        mark &= ~kn
        cand = np.flatnonzero(mark)
        val = np.zeros(len(cand), U.dtype); got = np.zeros(len(cand), bool)
        for o in lin_offs:  # the closest known neighbour first
            q = cand - o
            take = ~got & kn[q]
            val[take] = U[q[take]]
            got |= take
        U[cand[got]] = val[got]
        kn[cand[got]] = True
        front = cand[got]
    return U.reshape(known.shape)


def _exit_face(tgt, p: np.ndarray, direction: np.ndarray, k: int = 16,
               labels: np.ndarray | None = None) -> np.ndarray:
    """(m,) index of the face a link leaves the target through: of the ``k`` faces with the
    closest centroids to the link midpoints p (m, 3), the closest (exact point-triangle
    distance) whose outward normal points along the link ``direction`` (3,); the plain closest
    face where none does.  (At an edge between the articular face and the side wall the
    closest face alone can be the wrong one.)  With ``labels`` (per face), links whose ``k``
    candidates all carry one label take the closest-centroid face without the exact test."""
    from kneeprep.geometry.morph import closest_on_triangles
    k = min(k, len(tgt.f))
    _, cand = tgt.tree.query(p, k=k)
    cand = cand.reshape(len(p), k)
    if labels is not None:  # links among faces of one part only: that part, no exact test
        lc = labels[cand]
        same = (lc == lc[:, :1]).all(1)
        fi = cand[:, 0].copy()
        rest = np.flatnonzero(~same)
        if len(rest):
            fi[rest] = _exit_face(tgt, p[rest], direction, k)
        return fi
    tri = tgt.v[tgt.f[cand.ravel()]]
    q = closest_on_triangles(np.repeat(p, k, axis=0), tri[:, 0], tri[:, 1], tri[:, 2])
    d = np.linalg.norm(q - np.repeat(p, k, axis=0), axis=1).reshape(len(p), k)
    along = tgt.normals[cand] @ direction > 0.1
    d_al = np.where(along, d, np.inf)
    j = np.where(along.any(1), d_al.argmin(1), d.argmin(1))
    fi = cand[np.arange(len(p)), j]
    none = ~along.any(1)
    if none.any():
        fi[none] = tgt.closest(p[none])[2]
    return fi


def solve_field(tgt, face_lab: np.ndarray, top_label: int, deep_label: int, h: float | None = None,
                tol: float = 1e-5) -> HarmonicField:
    """The harmonic field u of the closed target ``tgt`` (a morph.Surface) with u = 1 on the
    faces labelled ``top_label``, 0 on ``deep_label``, no flux through the others."""
    h = GRID_H if h is None else h
    v = tgt.v
    pad = (EXTEND_LAYERS + 2) * h  # the extension stays off the grid's border
    lo = v.min(0) - pad; hi = v.max(0) + pad
    # an offset of the grid that no vertex coordinate is likely to meet exactly
    origin = lo + h * np.array([0.1234567, 0.2718281, 0.3141592])
    shape = tuple(int(s) for s in np.ceil((hi - origin) / h).astype(int) + 1)
    ins = inside_mask(v, tgt.f, origin, h, shape)
    idx = -np.ones(shape, np.int64)
    pts = np.argwhere(ins)
    n = len(pts)
    if n == 0:
        raise ValueError("no grid point inside the target (not closed, or thinner than the grid)")
    idx[ins] = np.arange(n)
    rows, cols, diag, rhs = [], [], np.zeros(n), np.zeros(n)
    ghosts = []
    links = {"dirichlet_top": 0, "dirichlet_deep": 0, "side": 0}
    for ax in range(3):
        for s in (-1, 1):
            q = pts.copy(); q[:, ax] += s
            inb = (q[:, ax] >= 0) & (q[:, ax] < shape[ax])
            j = np.full(n, -1, np.int64)
            j[inb] = idx[q[inb, 0], q[inb, 1], q[inb, 2]]
            a = j >= 0
            rows.append(np.flatnonzero(a)); cols.append(j[a])
            diag[a] += 1.0
            out = np.flatnonzero(~a)
            if len(out):
                mid = origin + h * (pts[out] + 0.5 * s * np.eye(3)[ax])
                fi = _exit_face(tgt, mid, s * np.eye(3)[ax], labels=face_lab)
                lab = face_lab[fi]
                top = lab == top_label; deep = lab == deep_label
                diag[out[top | deep]] += 1.0
                rhs[out[top]] += 1.0
                links["dirichlet_top"] += int(top.sum()); links["dirichlet_deep"] += int(deep.sum())
                links["side"] += int((~top & ~deep).sum())
                qo = q[out]; keep = inb[out]
                ghosts.append((qo[top & keep], 1.0)); ghosts.append((qo[deep & keep], 0.0))
    r = np.concatenate(rows); c = np.concatenate(cols)
    A = sp.csr_matrix((-np.ones(len(r)), (r, c)), shape=(n, n))
    # voxel components without a Dirichlet link get a tiny pull to 0.5 (the system stays SPD)
    eps = 1e-9
    A = A + sp.diags(diag + eps)
    b = rhs + eps * 0.5
    dinv = 1.0 / (diag + eps)
    M = sp.diags(dinv)
    x0 = np.full(n, 0.5)
    try:
        u_in, code = cg(A, b, x0=x0, rtol=tol, maxiter=5000, M=M)
    except TypeError:  # scipy < 1.12
        u_in, code = cg(A, b, x0=x0, tol=tol, maxiter=5000, M=M)
    U = np.zeros(shape, np.float32)
    U[ins] = u_in
    # ghost extension: the outside voxels across a Dirichlet link take the boundary value, the
    # other outside voxels the value of the closest inside-or-Dirichlet voxel (across the side
    # wall: the mirror of no flux; past an articular-side edge: the boundary value), so the
    # gradient near the faces and edges points along the field
    known = ins.copy()
    for q, val in ghosts:
        U[q[:, 0], q[:, 1], q[:, 2]] = val
        known[q[:, 0], q[:, 1], q[:, 2]] = True
    U = _extend(U, known, EXTEND_LAYERS)
    info = dict(grid_h=float(h), shape=list(shape), inside_voxels=int(n),
                inside_volume_mm3=float(n * h ** 3), cg_status=int(code), links=links)
    return HarmonicField(origin, h, ins, U, info)


def trace_down(field: HarmonicField, P: np.ndarray, stop: float | None = None,
               step: float | None = None, max_length: float = 20.0, up: bool = False):
    """Follow the field lines from the points P (k, 3) down the gradient to u <= ``stop``
    (``up``: up the gradient to u >= 1 - ``stop``).  Returns (ends (k, 3), paths list of
    (m_i, 3) arrays, reached (k,) bool)."""
    s = STEP_FRACTION * field.h if step is None else step
    stop = STOP_LEVEL if stop is None else stop
    sg = 1.0 if up else -1.0
    X = np.asarray(P, float).copy()
    k = len(X)
    active = np.ones(k, bool)
    paths = [[x.copy()] for x in X]
    n_max = int(np.ceil(max_length / s))
    for _ in range(n_max):
        a = np.flatnonzero(active)
        if not len(a):
            break
        g = field.gradient(X[a])
        gn = np.linalg.norm(g, axis=1)
        bad = gn < 1e-9
        d = sg * g / np.maximum(gn, 1e-300)[:, None]
        Xm = X[a] + 0.5 * s * d
        g2 = field.gradient(Xm)
        g2n = np.linalg.norm(g2, axis=1)
        bad |= g2n < 1e-9
        d2 = sg * g2 / np.maximum(g2n, 1e-300)[:, None]
        X[a[~bad]] += s * d2[~bad]
        active[a[bad]] = False
        for i in a[~bad]:
            paths[i].append(X[i].copy())
        u = field.value(X[a])
        active[a[(u >= 1.0 - stop) if up else (u <= stop)]] = False
    uu = field.value(X)
    reached = uu >= 1.0 - stop - 1e-6 if up else uu <= stop + 1e-6
    return X, [np.asarray(p) for p in paths], reached


def along_path(path: np.ndarray, frac: float) -> np.ndarray:
    """The point at arc-length fraction ``frac`` of a polyline (m, 3)."""
    if len(path) < 2:
        return path[0].copy()
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    cs = np.r_[0.0, np.cumsum(seg)]
    t = frac * cs[-1]
    j = int(np.clip(np.searchsorted(cs, t) - 1, 0, len(seg) - 1))
    w = (t - cs[j]) / max(seg[j], 1e-300)
    return path[j] + w * (path[j + 1] - path[j])


def applies(template_name: str, closed: bool) -> bool:
    return bool(ENABLED and closed and template_name in STRUCTURES)


def setup(cf, tgt, face_lab: np.ndarray, top_label: int, deep_label: int) -> dict:
    """Solve the field for a column fit ``cf`` (morph._ColumnFit) of a closed target and set
    ``cf.laplace`` (read by ``_ColumnFit.fit``).  Returns the report entry."""
    field = solve_field(tgt, face_lab, top_label, deep_label)
    cf.laplace = dict(field=field, tgt=tgt, face_lab=face_lab, labels=(top_label, deep_label))
    if MID_LAYOUT:
        cf.laplace["mid"] = mid_surface(field)
        if getattr(cf, "closed_relayout", None) is None:
            cf.closed_relayout = {}
        cf.fit_top_hook = fit_top_mid
    return dict(field.info)


def fit_bottom(cf, X: np.ndarray, P: np.ndarray):
    """Deep nodes (k, 3), in the order of ``cf.cols[:, 0]``: the ends, on the deep part, of the
    field lines through the articular nodes P (k, 3).  Nodes whose line does not reach the deep
    level take the deep point closest to their articular node.  Sets ``cf.laplace['paths']``."""
    if cf.laplace.get("deep") is not None:
        return cf.laplace["deep"]
    field = cf.laplace["field"]
    ends, paths, reached = trace_down(field, P)
    D = cf.bot_surf.closest(np.where(reached[:, None], ends, P))[0]
    if RAMP_ROWS > 0 and getattr(cf, "closed_relayout", None) is not None:
        from kneeprep.geometry import morph as M
        from kneeprep.geometry.closed_femoral import fit_bottom_closed
        from kneeprep.geometry.param2d import graph_depth
        D0 = getattr(cf, "fit_bottom_hook", fit_bottom_closed)(cf, X, P)
        if D0 is not None:
            B = cf.cols[:, 0]
            q = cf.topo.faces[M.TOP_BOTTOM[cf.t.kind][1]]
            e = np.unique(np.sort(np.concatenate([q[:, [k, (k + 1) % 4]] for k in range(4)]), 1),
                          axis=0)
            dep = graph_depth(e, len(X), B[cf.rim_col])[B]
            w = np.clip((dep - RAMP_FROM + 1) / (RAMP_ROWS + 1), 0.0, 1.0)
            w[~reached] = 0.0
            D = cf.bot_surf.closest(D0 + w[:, None] * (D - D0))[0]
            D[cf.rim_col] = D0[cf.rim_col]
            cf.laplace["paths"] = paths
            cf.laplace["reached"] = reached & (w >= 1.0)
            cf.laplace["info"] = dict(columns=int(len(P)), reached=int(reached.sum()),
                                      ramp_rows=int(RAMP_ROWS), ramp_from=int(RAMP_FROM))
            return D
    if RIM_ON_LINE and cf.bot_rim is not None:
        # the rim columns' lines run down the side wall a grid step inside it (first-order
        # boundary values): their ends go onto the deep rim line
        r = cf.rim_col
        D[r] = cf.bot_rim.closest(np.where(reached[r, None], ends[r], P[r]))[0]
    cf.laplace["paths"] = paths
    cf.laplace["reached"] = reached
    cf.laplace["info"] = dict(columns=int(len(P)), reached=int(reached.sum()),
                              path_mm_median=float(np.median([_plen(p) for p in paths])))
    return D


def inner_layers(cf, X: np.ndarray, P: np.ndarray, D: np.ndarray) -> None:
    """Inner layer nodes of every column at equal arc length along its field line (the line's
    end moved onto the deep node D), in place in X; with CURVED_LAYERS off nothing is done."""
    if not CURVED_LAYERS or "paths" not in cf.laplace:
        return
    nl = cf.cols.shape[1] - 1
    for i, path in enumerate(cf.laplace["paths"]):
        if not cf.laplace["reached"][i]:
            continue
        if cf.laplace.get("deep") is not None:  # mid layout: deep -> top, ends on the faces
            pth = np.vstack([D[i][None], path, P[i][None]])
            for k in range(1, nl):
                X[cf.cols[i, k]] = along_path(pth, k / nl)
            continue
        pth = np.vstack([path, D[i][None]])
        for k in range(1, nl):
            X[cf.cols[i, k]] = along_path(pth, 1.0 - k / nl)


def _plen(p: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) if len(p) > 1 else 0.0


def mid_surface(field: HarmonicField, level: float = 0.5):
    """The level surface u = ``level`` inside the target (marching cubes of the ghost-extended
    field, triangles whose centroid lies inside kept; the largest clean piece), a
    morph.Surface, or None."""
    from skimage.measure import marching_cubes
    from kneeprep.geometry.morph import Surface, _clean_sheet
    vv, ff, _, _ = marching_cubes(field.u, level, spacing=(field.h,) * 3)
    vv = vv + field.origin
    c = vv[ff].mean(1)
    ins = ndimage.map_coordinates(field.inside.astype(float), ((c - field.origin) / field.h).T,
                                  order=1, mode="constant", cval=0.0) > 0.5
    if ins.sum() < 10:
        return None
    used = np.unique(ff[ins])
    re = -np.ones(len(vv), np.int64); re[used] = np.arange(len(used))
    s = _clean_sheet(Surface(vv[used], re[ff[ins]]))
    return s if len(s.boundary_edges()) >= 3 else None


def fit_top_mid(cf, X: np.ndarray):
    """Hook ``cf.fit_top_hook``: the top face's nodes laid out on the mid-level surface, each
    column's articular node at the top end of its field line (rim columns on the articular rim
    line); the deep ends kept for :func:`fit_bottom`.  None = keep the sliding."""
    from kneeprep.geometry import morph as M
    from kneeprep.geometry.param2d import map_face_onto_sheet
    field = cf.laplace["field"]
    mid = cf.laplace.get("mid")
    if mid is None:
        cf.laplace["info"] = dict(mid_layout="no mid-level sheet")
        return None
    top = M.TOP_BOTTOM[cf.t.kind][0]
    T = cf.cols[:, -1]
    Y, minfo = map_face_onto_sheet(mid.v, mid.f, X, cf.topo.faces[top],
                                   density_sigma=MID_DENSITY_SIGMA,
                                   metric_iterations=MID_METRIC_ITERATIONS, X_ref=cf.topo.X0)
    if not np.isfinite(Y).all():
        cf.laplace["info"] = dict(mid_layout="the disk map of the mid-level sheet is not finite")
        return None
    Q = Y[T]
    up, pu, ru = trace_down(field, Q, up=True)
    dn, pd, rd = trace_down(field, Q)
    r = cf.rim_col
    P = cf.top_surf.closest(up)[0]
    P[r] = cf.top_rim.closest(up[r])[0]
    D = cf.bot_surf.closest(dn)[0]
    D[r] = cf.bot_rim.closest(dn[r])[0]
    cf.laplace["mid_nodes"] = Q
    cf.laplace["deep"] = D
    cf.laplace["paths"] = [np.vstack([b[::-1], a[1:]]) for a, b in zip(pu, pd)]  # deep -> top
    cf.laplace["reached"] = ru & rd
    cf.laplace["info"] = dict(mid_layout=True, mid_sheet_faces=int(len(mid.f)), columns=int(len(Q)),
                              reached_top=int(ru.sum()), reached_deep=int(rd.sum()),
                              rim_anchors=minfo.get("anchors") if isinstance(minfo, dict) else None)
    return P

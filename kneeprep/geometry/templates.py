"""Parametric hexahedral templates of knee cartilage and menisci.

A template is a structured hex8 mesh (Abaqus C3D8 node order) in a canonical *template frame*
(mm) of a RIGHT knee: x anterior, y superior, z lateral (the OpenSim convention).  It carries
named node sets, element sets and element-face surfaces, per-element local axes (rows = axes
1, 2, 3; axis 3 = circumferential fibre for menisci) and a ``face_label`` per boundary face that
the morphing uses to match each template face with the right part of the target surface.

Builders (all lengths mm):

* :func:`plate_template` - elliptical plate with an O-grid (tibial, patellar cartilage).
* :func:`meniscus_template` - C-shaped wedge swept around the superior axis.
* :func:`sheet_template` - curved U-shaped sheet for the femoral cartilage (trochlea +
  two condyles), swept around the flexion (lateral) axis.

Files: :func:`write_template` / :func:`read_template` store a template as VTU (meshio) with the
sets as int8 masks (point data ``set_<name>``, cell data ``eset_<name>``, face surfaces as cell
data ``surf_<name>`` = bit mask of the element's faces 0..5) plus the local axes (cell data
``axis1``, ``axis2``, ``axis3``) and the metadata in the VTU's companion JSON.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from kneeprep.errors import MeshError
from kneeprep.geometry.quality import HEX_FACES  # hex8 faces, Abaqus S1..S6 order, outward normals

#: Anatomical axes of the template frame (rows: anterior, superior, lateral of a right knee).
TEMPLATE_AXES = np.eye(3)


@dataclass
class HexTemplate:
    """A hex8 template in the template frame (mm).

    nodes (n, 3) mm; elements (m, 8) int; element_axes (m, 3, 3) rows = axes 1, 2, 3.
    node_sets / element_sets: name -> index arrays.  surfaces: name -> (k, 2) (element, face).
    face_parts: the surface names that partition the boundary (used to match the target).
    kind: "plate", "meniscus" or "sheet".  side: "right" or "left".  thickness_axis: for
    cartilage, the template-frame direction from the deep face to the articular face at the
    template centre (unit (3,)); params: the generator parameters.
    """
    name: str
    kind: str
    nodes: np.ndarray
    elements: np.ndarray
    element_axes: np.ndarray
    node_sets: dict[str, np.ndarray] = field(default_factory=dict)
    element_sets: dict[str, np.ndarray] = field(default_factory=dict)
    surfaces: dict[str, np.ndarray] = field(default_factory=dict)
    face_parts: tuple[str, ...] = ()
    side: str = "right"
    params: dict = field(default_factory=dict)

    def mirrored(self) -> "HexTemplate":
        """The same template for the other knee: z (lateral) -> -z, element node order fixed so
        every element stays right-handed; axes mirrored as vectors."""
        nodes = self.nodes * np.array([1.0, 1.0, -1.0])
        # swapping the bottom and top quads' orientation keeps det J > 0
        el = self.elements[:, [0, 3, 2, 1, 4, 7, 6, 5]]
        # faces: 0 (0123) -> (0321)=same face, 1 same, 2 (0451)->(0,4,7,3)=old face 5; 3<->4
        fmap = np.array([0, 1, 5, 4, 3, 2])
        axes = self.element_axes * np.array([1.0, 1.0, -1.0])[None, None, :]
        axes[:, 0] *= -1.0  # keep the axes right-handed (axis1 x axis2 = axis3)
        surfaces = {k: np.column_stack([v[:, 0], fmap[v[:, 1]]]) for k, v in self.surfaces.items()}
        return HexTemplate(self.name, self.kind, nodes, el, axes, dict(self.node_sets),
                           dict(self.element_sets), surfaces, self.face_parts,
                           "left" if self.side == "right" else "right", dict(self.params))


# --------------------------------------------------------------------------- structured blocks
def _grid_elements(shape: tuple[int, int, int], offset: int = 0) -> np.ndarray:
    """Hex8 connectivity of a structured (ni, nj, nk)-cell block whose nodes are numbered
    i + (ni+1) * (j + (nj+1) * k)."""
    ni, nj, nk = shape
    idx = np.arange((ni + 1) * (nj + 1) * (nk + 1)).reshape(nk + 1, nj + 1, ni + 1)
    a = idx[:-1, :-1, :-1]; b = idx[:-1, :-1, 1:]; c = idx[:-1, 1:, 1:]; d = idx[:-1, 1:, :-1]
    e = idx[1:, :-1, :-1]; f = idx[1:, :-1, 1:]; g = idx[1:, 1:, 1:]; h = idx[1:, 1:, :-1]
    el = np.stack([a, b, c, d, e, f, g, h], axis=-1).reshape(-1, 8)
    return el + offset


def coincident_roots(points: np.ndarray, tol: float) -> np.ndarray:
    """Cluster label (n,) of points (n, d) chained by distances <= ``tol``: the smallest index of
    each cluster (union-find over the close pairs; the order of the pairs does not matter)."""
    from scipy.spatial import cKDTree
    pairs = cKDTree(points).query_pairs(tol, output_type="ndarray")
    parent = np.arange(len(points))
    for a, b in pairs:
        ra, rb = a, b
        while parent[ra] != ra:
            ra = parent[ra]
        while parent[rb] != rb:
            rb = parent[rb]
        if ra != rb:
            parent[max(ra, rb)] = min(ra, rb)
    for i in range(len(parent)):
        r = i
        while parent[r] != r:
            r = parent[r]
        parent[i] = r
    return parent


def _merge_nodes(nodes: np.ndarray, elements: np.ndarray, tol: float = 1e-7):
    """Merge coincident nodes (block interfaces); returns (nodes, elements)."""
    keep, inv = np.unique(coincident_roots(nodes, tol), return_inverse=True)
    return nodes[keep], inv[elements]


def hex_corner_jacobians(nodes: np.ndarray, elements: np.ndarray) -> np.ndarray:
    """Scaled Jacobian at the 8 corners of each hex8 element, (m, 8), dimensionless."""
    x = nodes[elements]
    nb = np.array([[1, 3, 4], [2, 0, 5], [3, 1, 6], [0, 2, 7],
                   [7, 5, 0], [4, 6, 1], [5, 7, 2], [6, 4, 3]])
    out = np.empty(x.shape[:2])
    for c in range(8):
        e = x[:, nb[c]] - x[:, c:c + 1]
        n = np.linalg.norm(e, axis=2)
        det = np.einsum("ij,ij->i", e[:, 0], np.cross(e[:, 1], e[:, 2]))
        out[:, c] = det / np.maximum(n.prod(axis=1), 1e-300)
    return out


def _orient(nodes: np.ndarray, elements: np.ndarray) -> np.ndarray:
    """Make every element right-handed (positive Jacobian)."""
    sj = hex_corner_jacobians(nodes, elements).mean(axis=1)
    el = elements.copy()
    bad = sj < 0
    el[bad] = el[bad][:, [0, 3, 2, 1, 4, 7, 6, 5]]
    return el


def boundary_faces(elements: np.ndarray) -> np.ndarray:
    """(k, 2) (element, face) pairs of faces not shared by two elements."""
    f = elements[:, HEX_FACES].reshape(-1, 4)
    key = np.sort(f, axis=1)
    _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    b = np.flatnonzero(cnt[inv.ravel()] == 1)
    return np.column_stack([b // 6, b % 6])


def face_nodes(elements: np.ndarray, surf: np.ndarray) -> np.ndarray:
    """(k, 4) node indices of (element, face) pairs."""
    return elements[surf[:, 0]][np.arange(len(surf))[:, None], HEX_FACES[surf[:, 1]]]


def _face_centres(nodes, elements, surf):
    return nodes[face_nodes(elements, surf)].mean(axis=1)


def _finish(name, kind, nodes, elements, axes_fn, classify, params, extra_esets=None):
    """Orient elements, find boundary faces, label them with ``classify(centres, normals)`` ->
    array of part names, and build sets."""
    elements = _orient(nodes, elements)
    bf = boundary_faces(elements)
    fn = nodes[face_nodes(elements, bf)]
    centres = fn.mean(axis=1)
    normals = np.cross(fn[:, 2] - fn[:, 0], fn[:, 3] - fn[:, 1])
    ec = nodes[elements].mean(axis=1)
    # outward normal: away from the element centre
    s = np.sign(np.einsum("ij,ij->i", normals, centres - ec[bf[:, 0]]))
    normals = normals * s[:, None]
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    labels = classify(centres, normals)
    parts = tuple(dict.fromkeys(labels.tolist()))
    surfaces = {p: bf[labels == p] for p in parts}
    node_sets = {p: np.unique(face_nodes(elements, s)) for p, s in surfaces.items()}
    element_sets = {p: np.unique(s[:, 0]) for p, s in surfaces.items()}
    node_sets["all"] = np.arange(len(nodes))
    element_sets["all"] = np.arange(len(elements))
    for k, v in (extra_esets or {}).items():
        element_sets[k] = np.asarray(v)
        node_sets[k] = np.unique(elements[v])
    axes = axes_fn(nodes, elements)
    return HexTemplate(name, kind, nodes, elements, axes, node_sets, element_sets, surfaces,
                       parts, "right", dict(params))


def _frame_axes(a3: np.ndarray, a2_hint: np.ndarray) -> np.ndarray:
    """Orthonormal rows (axis1, axis2, axis3) with axis3 = a3, axis2 close to a2_hint."""
    a3 = a3 / np.linalg.norm(a3, axis=1, keepdims=True)
    a2 = a2_hint - np.einsum("ij,ij->i", a2_hint, a3)[:, None] * a3
    a2 /= np.linalg.norm(a2, axis=1, keepdims=True)
    a1 = np.cross(a2, a3)
    return np.stack([a1, a2, a3], axis=1)


# --------------------------------------------------------------------------- plate (O-grid)
def _ring_t(n_ring: int, grading: float = 1.0) -> np.ndarray:
    """Radial blend parameters (n_ring + 1,) of the O-grid ring rows, 0 (core) .. 1 (rim)."""
    if grading == 1.0:
        return np.linspace(0, 1, n_ring + 1)
    w = float(grading) ** np.arange(n_ring)
    return np.r_[0.0, np.cumsum(w)] / w.sum()


def _ring_point(side: int, u: np.ndarray, t: np.ndarray, core_frac: float = 0.55) -> np.ndarray:
    """Points (k, 2) of the O-grid ring of side ``side`` (0..3, counter-clockwise) at edge
    parameter u (-1..1 along the core square's edge) and radial blend t (0 core .. 1 circle)."""
    s = core_frac / np.sqrt(2.0)
    a = side * np.pi / 2
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    sq = np.stack([np.ones_like(u) * s, u * s], -1) @ rot.T
    circ = sq / np.linalg.norm(sq, axis=1, keepdims=True)
    return sq * (1 - t)[:, None] + circ * t[:, None]


def _refined_rim_quads(n_core: int, n_ring: int, fine_rows: int, grading: float = 1.0,
                       scale=(1.0, 1.0)):
    """Outer part of an O-grid ring with 3 x the cells around: one row of 1:3 transition cells
    (each coarse cell -> 4 quads: a bottom trapezoid under 3 top quads) and ``fine_rows`` rows of
    fine cells out to the rim.  Returns (points (k, 2), quads (q, 4) counter-clockwise); points
    shared between sides and with the coarse ring are duplicated (merged later).

    The two inner nodes of a transition cell sit at the height w / 3 above its coarse edge
    (w = coarse edge length after scaling the disk by ``scale`` = the plate's semi-axes), so
    the trapezoid and the two outer top quads meet at 45 / 135 deg corners (scaled Jacobian
    ~0.7) whatever the row height; clipped to 20-80 % of the row."""
    t = _ring_t(n_ring, grading)
    j0 = n_ring - fine_rows - 1            # coarse row index where the transition starts
    ta, tb = t[j0], t[j0 + 1]
    sc = np.asarray(scale, float)
    pts, quads = [], []
    n = 0
    for side in range(4):
        uc = np.linspace(-1, 1, n_core + 1)
        uf = np.linspace(-1, 1, 3 * n_core + 1)
        A = _ring_point(side, uc, np.full_like(uc, ta))                 # coarse nodes, bottom
        uh = 0.5 * (uc[:-1] + uc[1:])
        h = np.linalg.norm((_ring_point(side, uh, np.full_like(uh, tb))
                            - _ring_point(side, uh, np.full_like(uh, ta))) * sc, axis=1)
        w = np.linalg.norm((A[1:] - A[:-1]) * sc, axis=1)
        frac = np.clip(w / (3.0 * h), 0.2, 0.8)                        # per coarse cell
        um = uf[np.arange(3 * n_core + 1) % 3 != 0]                     # 2 per coarse cell
        M = _ring_point(side, um, ta + (tb - ta) * np.repeat(frac, 2))
        rows = [_ring_point(side, uf, np.full_like(uf, tv)) for tv in t[j0 + 1:]]
        iA = n + np.arange(len(A)); n += len(A)
        iM = n + np.arange(len(M)).reshape(n_core, 2); n += len(M)
        iR = [n + k * len(uf) + np.arange(len(uf)) for k in range(len(rows))]
        n += len(rows) * len(uf)
        pts += [A, M] + rows
        T0 = iR[0]
        for i in range(n_core):
            a, b = iA[i], iA[i + 1]
            p1, p2 = iM[i]
            t0, t1, t2, t3 = T0[3 * i:3 * i + 4]
            quads += [[a, b, p2, p1], [a, p1, t1, t0], [p1, p2, t2, t1], [p2, b, t3, t2]]
        for k in range(fine_rows):
            lo, hi = iR[k], iR[k + 1]
            quads += np.column_stack([lo[:-1], lo[1:], hi[1:], hi[:-1]]).tolist()
    return np.concatenate(pts), np.asarray(quads, dtype=np.int64)


def _ogrid_disk(n_core: int, n_ring: int, core_frac: float = 0.55, grading: float = 1.0,
                t_of_rows: np.ndarray | None = None):
    """2D O-grid of the unit disk: list of (ni+1, nj+1, 2) point blocks.  ``grading``: ratio of
    the radial widths of successive ring cells going out (1 = even; < 1 = narrower toward the
    rim, geometric).  ``t_of_rows`` (n_ring + 1,): explicit radial blend parameters of the ring
    rows instead (a ring that stops short of the rim)."""
    s = core_frac / np.sqrt(2.0)
    u = np.linspace(-1, 1, n_core + 1)
    blocks = []
    U, V = np.meshgrid(u, u, indexing="xy")
    cx, cy = U * s, V * s
    blocks.append(np.stack([cx, cy], -1))
    t = _ring_t(n_ring, grading) if t_of_rows is None else np.asarray(t_of_rows, float)
    for side in range(4):
        # edge of the core square from corner to corner (counter-clockwise)
        edge_u = np.linspace(-1, 1, n_core + 1)
        rot = np.array([[np.cos(side * np.pi / 2), -np.sin(side * np.pi / 2)],
                        [np.sin(side * np.pi / 2), np.cos(side * np.pi / 2)]])
        sq = np.stack([np.ones_like(edge_u) * s, edge_u * s], -1) @ rot.T  # right edge rotated
        ang = np.arctan2(sq[:, 1], sq[:, 0])
        circ = np.stack([np.cos(ang), np.sin(ang)], -1)
        # blend radially (ring block axes: i along edge, j radial)
        pts = sq[None, :, :] * (1 - t)[:, None, None] + circ[None, :, :] * t[:, None, None]
        blocks.append(pts)
    return blocks


def plate_template(name: str, semi_ap: float, semi_ml: float, thickness: float, n_core: int,
                   n_ring: int, n_layers: int, dome: float = 0.0, tilt_normal=(0.0, 1.0, 0.0),
                   ring_grading: float = 1.0, rim_refine: int = 1,
                   rim_fine_rows: int = 1) -> HexTemplate:
    """Elliptical cartilage plate (O-grid) with ``n_layers`` elements through the thickness.

    Parameters
    ----------
    semi_ap, semi_ml : float
        Semi-axes [mm] along anterior (x) and lateral (z) of the template frame.
    thickness : float
        Plate thickness [mm]; deep face at y = 0, articular face at y = thickness (+ dome).
    n_core, n_ring : int
        Cells along each side of the central block and radially in the ring.
    n_layers : int
        Elements through the thickness (>= 2).
    dome : float
        Height [mm] of a paraboloid added to both faces (negative = concave articular face).
    tilt_normal : (3,) float
        Direction of the plate's thickness axis (deep -> articular) in the template frame;
        (0, 1, 0) for tibial cartilage (superior), (-1, 0, 0) for patellar (posterior).
    ring_grading : float
        Ratio of the radial widths of successive ring cells outward (geometric; 1 = even,
        < 1 = narrower toward the rim, where real cartilage thins out, so the rim elements'
        in-plane size follows their height).
    rim_refine : int
        1 (plain O-grid) or 3: the outer ``rim_fine_rows`` ring rows have 3 x as many cells
        around the plate (12 ``n_core`` rim cells instead of 4 ``n_core``), joined to the
        coarse ring by one row of conforming 1:3 transition cells (4 quads per coarse cell,
        extruded through the thickness like the rest).  Shorter rim edges let a thin rim
        column keep its aspect ratio (rim edge s, rim height h over n layers: AR >= s n / h).
    rim_fine_rows : int
        Ring rows outside the transition row (>= 1; with ``rim_refine`` 3, ``n_ring`` must be
        >= ``rim_fine_rows`` + 2).
    """
    if not 0.2 <= ring_grading <= 5.0:
        raise MeshError(f"template {name}: ring_grading={ring_grading}, expected 0.2..5")
    if n_layers < 2:
        raise MeshError(f"template {name}: n_layers={n_layers}, expected >= 2")
    if rim_refine not in (1, 3):
        raise MeshError(f"template {name}: rim_refine={rim_refine}, expected 1 or 3")
    if rim_refine == 3 and not (rim_fine_rows >= 1 and n_ring >= rim_fine_rows + 2):
        raise MeshError(f"template {name}: rim_fine_rows={rim_fine_rows} with n_ring={n_ring},"
                        " expected 1 <= rim_fine_rows <= n_ring - 2")
    all_nodes, all_el, off = [], [], 0
    zs = np.linspace(0.0, 1.0, n_layers + 1)
    if rim_refine == 1:
        blocks2d = _ogrid_disk(n_core, n_ring, grading=ring_grading)
    else:
        blocks2d = _ogrid_disk(n_core, n_ring - rim_fine_rows - 1, grading=ring_grading,
                               t_of_rows=_ring_t(n_ring, ring_grading)[:n_ring - rim_fine_rows])
        xy, quads = _refined_rim_quads(n_core, n_ring, rim_fine_rows, ring_grading,
                                       scale=(semi_ap, semi_ml))
        r2 = xy[:, 0] ** 2 + xy[:, 1] ** 2
        x = xy[:, 0] * semi_ap
        z = xy[:, 1] * semi_ml
        layers = [np.column_stack([x, dome * (1 - r2) + thickness * w, z]) for w in zs]
        all_nodes.append(np.concatenate(layers))
        nq = len(xy)
        all_el.append(np.concatenate([np.column_stack([quads + k * nq, quads + (k + 1) * nq])
                                      for k in range(n_layers)]) + off)
        off += len(layers) * nq
    for b in blocks2d:
        nj1, ni1 = b.shape[:2]
        xy = b.reshape(-1, 2)
        x = xy[:, 0] * semi_ap
        z = xy[:, 1] * semi_ml
        r2 = xy[:, 0] ** 2 + xy[:, 1] ** 2
        layers = [np.column_stack([x, dome * (1 - r2) + thickness * w, z]) for w in zs]
        all_nodes.append(np.concatenate(layers))
        all_el.append(_grid_elements((ni1 - 1, nj1 - 1, n_layers), off))
        off += len(layers) * len(xy)
    nodes, elements = _merge_nodes(np.concatenate(all_nodes), np.concatenate(all_el))
    n_t = np.asarray(tilt_normal, float) / np.linalg.norm(tilt_normal)
    R = _rotation_between(np.array([0.0, 1.0, 0.0]), n_t)
    nodes = nodes @ R.T

    def classify(c, n):
        d = n @ n_t
        lab = np.where(d > 0.7, "articular", np.where(d < -0.7, "deep", "side"))
        return lab

    def axes_fn(nd, el):
        a3 = np.tile(n_t, (len(el), 1))
        hint = np.tile(R @ np.array([1.0, 0.0, 0.0]), (len(el), 1))
        return _frame_axes(a3, hint)  # axis 3 = thickness direction for cartilage

    params = dict(semi_ap=semi_ap, semi_ml=semi_ml, thickness=thickness, n_core=n_core,
                  n_ring=n_ring, n_layers=n_layers, dome=dome, tilt_normal=list(map(float, n_t)),
                  ring_grading=float(ring_grading))
    if rim_refine != 1:
        params.update(rim_refine=int(rim_refine), rim_fine_rows=int(rim_fine_rows))
    t = _finish(name, "plate", nodes, elements, axes_fn, classify, params)
    t.params["thickness_axis"] = list(map(float, n_t))
    return t


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotation matrix taking unit vector a to unit vector b."""
    a = a / np.linalg.norm(a); b = b / np.linalg.norm(b)
    v = np.cross(a, b); c = float(a @ b)
    if np.linalg.norm(v) < 1e-12:
        if c > 0:
            return np.eye(3)
        p = np.array([1.0, 0, 0]) if abs(a[0]) < 0.9 else np.array([0, 0, 1.0])
        p = p - (p @ a) * a; p /= np.linalg.norm(p)
        return 2 * np.outer(p, p) - np.eye(3)
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1 + c)


# --------------------------------------------------------------------------- meniscus
def meniscus_template(name: str, radius_outer: float, width: float, height_outer: float,
                      height_inner: float, arc_deg: float, n_circ: int, n_radial: int,
                      n_height: int, opening_dir=(0.0, 0.0, 1.0), horn_fraction: float = 0.15,
                      posterior_widening: float = 0.3, horn_taper: float = 1.0,
                      horn_taper_fraction: float = 0.0, horn_straight: float = 0.0,
                      horn_narrow: float = 1.0,
                      horn_straight_posterior: float | None = None) -> HexTemplate:
    """C-shaped meniscus: a trapezoidal wedge (outer wall ``height_outer``, inner edge
    ``height_inner``, flat inferior face at y = 0, superior face sloping down inward) swept
    around the superior (y) axis through ``arc_deg`` degrees.

    The C opens toward ``opening_dir`` (template frame; (0,0,1) lateral for a medial meniscus,
    (0,0,-1) for a lateral one).  The arc runs from the anterior horn (x > 0) to the posterior
    horn (x < 0); the posterior part is ``posterior_widening`` times wider (real menisci have a
    wider posterior horn; it also makes the template chiral so a mirrored one does not fit).
    Element axes: axis 1 radial (outward), axis 2 superior, axis 3 circumferential (fibre,
    anterior -> posterior).  Element sets ``anterior_horn`` / ``posterior_horn``: the first /
    last ``horn_fraction`` of the arc; node sets of the same names plus ``*_end`` (end caps).
    ``horn_taper`` < 1: over the first / last ``horn_taper_fraction`` of the arc the outer
    wall height shrinks smoothly (cosine ramp) to ``horn_taper`` x ``height_outer`` at the end
    caps (not below ``height_inner``; the inner edge keeps its height, so the horn elements
    keep their aspect ratio): meniscal horns thin toward their insertions; 1 = no taper.
    ``horn_straight`` > 0 [mm]: each end of the arc continues straight along the arc's
    tangent for this length (measured at mid-width), so the horns run out like the legs of a
    U instead of curling on around the circle; the stations are spread evenly along the
    whole mid-width centreline (arc plus legs), the leg stations are parallel cross-sections.
    The element axes and face labels then use the frame of the nearest station; 0 = the
    circular arc only (the default, unchanged).  ``horn_straight_posterior`` [mm]: the
    posterior leg's length when it differs from the anterior one (None: ``horn_straight``).
    ``horn_narrow`` < 1: over the same ``horn_taper_fraction`` the width shrinks by the same
    cosine ramp to ``horn_narrow`` x its value at the end caps (periphery kept, the inner rim
    moves out); 1 = no narrowing.
    """
    if min(n_circ, n_radial, n_height) < 2:
        raise MeshError(f"template {name}: need >= 2 elements in every direction")
    op = np.asarray(opening_dir, float); op /= np.linalg.norm(op)
    # angle phi around y measured from the opening direction; arc covers the far side
    half = np.deg2rad(arc_deg) / 2.0
    phis = np.linspace(-half, half, n_circ + 1) + np.pi
    ai = np.linspace(0, 1, n_radial + 1)   # 0 inner edge -> 1 outer wall
    hj = np.linspace(0, 1, n_height + 1)
    base = np.arctan2(op[0], op[2])
    pts = np.empty((n_height + 1, n_radial + 1, n_circ + 1, 3))
    sarc = np.linspace(0, 1, n_circ + 1)
    taper = np.ones(n_circ + 1)
    narrow = np.ones(n_circ + 1)
    if not 0.0 < horn_narrow <= 1.0:
        raise MeshError(f"template {name}: horn_narrow={horn_narrow}, expected 0 < value <= 1")
    if (horn_taper < 1.0 or horn_narrow < 1.0) and horn_taper_fraction > 0:
        dist_end = np.minimum(sarc, 1 - sarc) / horn_taper_fraction  # 0 at an end cap
        ramp = 0.5 * (1 - np.cos(np.pi * np.clip(dist_end, 0, 1)))  # 0 at the end, 1 inside
        taper = horn_taper + (1 - horn_taper) * ramp
        narrow = horn_narrow + (1 - horn_narrow) * ramp
    hs_post = horn_straight if horn_straight_posterior is None else float(horn_straight_posterior)
    if horn_straight < 0 or hs_post < 0:
        raise MeshError(f"template {name}: horn_straight={horn_straight}, "
                        f"horn_straight_posterior={horn_straight_posterior}, expected >= 0 mm")
    legs = horn_straight > 0 or hs_post > 0
    leg = np.zeros(n_circ + 1)  # offset along the end tangent (mm), legs only
    if legs:
        # which end of the arc (angle -half or +half) becomes the anterior horn (x > 0; the
        # arc is re-ordered anterior -> posterior below)
        x0, x1 = np.sin(base + np.pi - half), np.sin(base + np.pi + half)
        l0, l1 = (horn_straight, hs_post) if x0 >= x1 else (hs_post, horn_straight)
        r_mid = radius_outer - 0.5 * width
        la = r_mid * 2 * half
        sk = np.linspace(0.0, l0 + la + l1, n_circ + 1)
        phis = np.pi + np.clip(-half + (sk - l0) / r_mid, -half, half)
        leg = np.where(sk < l0, sk - l0, np.maximum(sk - l0 - la, 0.0))
    st_er = np.empty((n_circ + 1, 3)); st_c = np.empty((n_circ + 1, 3))
    for k, phi in enumerate(phis):
        ang = base + phi
        e_r = np.array([np.sin(ang), 0.0, np.cos(ang)])
        e_t = np.array([np.cos(ang), 0.0, -np.sin(ang)])  # d e_r / d ang
        # posterior (x < 0) part wider: s in [0,1] along arc; width grows toward the posterior
        post = max(0.0, -e_r[0])
        w = width * (1 + posterior_widening * post) * narrow[k]
        r = radius_outer - w * (1 - ai)
        h_out = max(height_inner, height_outer * taper[k])
        hmax = height_inner + (h_out - height_inner) * ai
        for j, h in enumerate(hj):
            pts[j, :, k] = (r[:, None] * e_r[None, :] + leg[k] * e_t[None, :]
                            + (h * hmax)[:, None] * np.array([0, 1.0, 0]))
        st_er[k] = e_r; st_c[k] = pts[:, :, k].reshape(-1, 3).mean(0) * np.array([1.0, 0, 1.0])
    # make sure the arc runs anterior -> posterior
    if pts[0, -1, 0, 0] < pts[0, -1, -1, 0]:
        pts = pts[:, :, ::-1]; st_er = st_er[::-1]; st_c = st_c[::-1]

    def radial_at(c, unit=True):
        """Horizontal outward radial direction (m, 3) at points c (m, 3): from the arc
        centre (unit length if ``unit``), or with legs the nearest station's (unit)."""
        if not legs:
            rad = c - centre_xz; rad[:, 1] = 0
            return rad / np.linalg.norm(rad, axis=1, keepdims=True) if unit else rad
        cc = c * np.array([1.0, 0, 1.0])
        k = np.argmin(((cc[:, None, :] - st_c[None, :, :]) ** 2).sum(-1), axis=1)
        return st_er[k].copy()
    # grid index i = circumferential (fastest), j = radial, k = height
    nodes = pts.reshape(-1, 3)
    elements = _grid_elements((n_circ, n_radial, n_height))
    eidx = np.arange(len(elements)).reshape(n_height, n_radial, n_circ)
    nh = max(1, int(round(horn_fraction * n_circ)))
    ant = eidx[:, :, :nh].ravel(); post = eidx[:, :, -nh:].ravel()
    centre_xz = np.zeros(3)

    def classify(c, n):
        rad = radial_at(c)
        # circumferential tangent at the face centre
        tan = np.cross(np.array([0, 1.0, 0])[None, :], rad)
        lab = np.full(len(c), "superior", dtype=object)
        lab[n[:, 1] < -0.7] = "inferior"
        lab[(n * rad).sum(1) > 0.7] = "periphery"
        lab[(n * rad).sum(1) < -0.7] = "inner_rim"
        end = np.abs((n * tan).sum(1)) > 0.7
        # which end: anterior (x>0) or posterior
        lab[end & (c[:, 0] > 0)] = "anterior_end"
        lab[end & (c[:, 0] <= 0)] = "posterior_end"
        return lab.astype(str)

    def axes_fn(nd, el):
        # axis 3 = circumferential (tangent of the arc, horizontal), axis 2 = superior,
        # axis 1 = axis 2 x axis 3 (radial)
        c = nd[el].mean(1); rad = radial_at(c, unit=False)
        a3 = np.cross(np.array([0, 1.0, 0])[None, :], rad)
        return _frame_axes(a3, np.tile([0, 1.0, 0], (len(el), 1)))

    params = dict(radius_outer=radius_outer, width=width, height_outer=height_outer,
                  height_inner=height_inner, arc_deg=arc_deg, n_circ=n_circ,
                  n_radial=n_radial, n_height=n_height, opening_dir=list(map(float, op)),
                  horn_fraction=horn_fraction, posterior_widening=posterior_widening)
    if horn_taper < 1.0 and horn_taper_fraction > 0:
        params.update(horn_taper=horn_taper, horn_taper_fraction=horn_taper_fraction)
    if legs:
        params.update(horn_straight=float(horn_straight))
        if horn_straight_posterior is not None and hs_post != horn_straight:
            params.update(horn_straight_posterior=hs_post)
    if horn_narrow < 1.0 and horn_taper_fraction > 0:
        params.update(horn_narrow=float(horn_narrow), horn_taper_fraction=horn_taper_fraction)
    t = _finish(name, "meniscus", nodes, elements, axes_fn, classify, params,
                extra_esets={"anterior_horn": ant, "posterior_horn": post})
    t.node_sets["anterior_horn_end"] = t.node_sets.pop("anterior_end")
    t.node_sets["posterior_horn_end"] = t.node_sets.pop("posterior_end")
    t.surfaces["anterior_horn_end"] = t.surfaces.pop("anterior_end")
    t.surfaces["posterior_horn_end"] = t.surfaces.pop("posterior_end")
    t.element_sets.pop("anterior_end"); t.element_sets.pop("posterior_end")
    t.face_parts = tuple("anterior_horn_end" if p == "anterior_end" else
                         "posterior_horn_end" if p == "posterior_end" else p for p in t.face_parts)
    return t


# --------------------------------------------------------------------------- femoral sheet
def _loop_2d(quads: np.ndarray) -> np.ndarray:
    """Ordered node loop (k,) of the boundary of a disk-like 2D quad mesh (edges used once)."""
    e = np.concatenate([quads[:, [i, (i + 1) % 4]] for i in range(4)])
    key = np.sort(e, axis=1)
    u, c = np.unique(key, axis=0, return_counts=True)
    b = u[c == 1]
    nb: dict[int, list[int]] = {}
    for a, bb in b:
        nb.setdefault(int(a), []).append(int(bb)); nb.setdefault(int(bb), []).append(int(a))
    if any(len(v) != 2 for v in nb.values()):
        raise MeshError("sheet template core: boundary is not a single simple loop")
    start = int(b[0, 0]); loop = [start]; prev = -1; cur = start
    while True:
        nxt = [v for v in nb[cur] if v != prev][0]
        if nxt == start:
            break
        loop.append(nxt); prev, cur = cur, nxt
    if len(loop) != len(nb):
        raise MeshError("sheet template core: boundary has more than one loop")
    return np.array(loop, np.int64)


def _sheet_ring_2d(s_lo: float, s_hi: float, width_ml: float, s_roof: float | None,
                   notch_ml: float, n_s: int, n_z: int, ring_width: float, n_ring: int,
                   corner_round: float):
    """2D quad mesh (param coordinates s along the arc [mm], z medial-lateral [mm]) of the U
    sheet: a structured core inset by ``ring_width`` on every side plus ``n_ring`` rows of
    cells around its whole boundary (O-grid-like), so no boundary node is a grid corner.

    Returns (points (n, 2), quads (m, 4) counter-clockwise in (s, z), ring row (m,) int: 0 =
    core, 1..n_ring counted outward)."""
    w = ring_width
    notch = s_roof is not None and notch_ml > 0

    def lines(bounds, n_total):
        lengths = np.diff(bounds)
        counts = np.maximum(1, np.round(n_total * lengths / lengths.sum()).astype(int))
        return np.unique(np.concatenate([np.linspace(a, b, k + 1) for a, b, k in
                                         zip(bounds[:-1], bounds[1:], counts)]))
    sb = [s_lo + w, s_roof + w, s_hi - w] if notch else [s_lo + w, s_hi - w]
    zb = ([-width_ml / 2 + w, -notch_ml / 2 - w, notch_ml / 2 + w, width_ml / 2 - w] if notch
          else [-width_ml / 2 + w, width_ml / 2 - w])
    if min(np.diff(sb).min(), np.diff(zb).min()) <= 0:
        raise MeshError(f"sheet template: ring_width {w} mm leaves no core (arc / notch / width "
                        f"too small)")
    sl = lines(np.array(sb), n_s); zl = lines(np.array(zb), n_z)
    S, Z = np.meshgrid(sl, zl, indexing="xy")   # (nz, ns)
    pts = np.column_stack([S.ravel(), Z.ravel()])
    ns = len(sl)
    idx = np.arange(len(pts)).reshape(len(zl), ns)
    q = np.stack([idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]], -1).reshape(-1, 4)
    c = pts[q].mean(1)
    if notch:
        q = q[~((np.abs(c[:, 1]) < notch_ml / 2 + w) & (c[:, 0] < s_roof + w))]
    used, inv = np.unique(q, return_inverse=True)
    pts = pts[used]; q = inv.reshape(-1, 4)
    loop = _loop_2d(q)
    P = pts[loop]
    area = 0.5 * np.sum(P[:, 0] * np.roll(P[:, 1], -1) - np.roll(P[:, 0], -1) * P[:, 1])
    if area < 0:
        loop = loop[::-1]; P = P[::-1]
    e_out = np.roll(P, -1, axis=0) - P             # edge i: P[i] -> P[i+1]
    e_out /= np.linalg.norm(e_out, axis=1, keepdims=True)
    n_edge = np.column_stack([e_out[:, 1], -e_out[:, 0]])   # outward (right of a CCW loop)
    n1 = np.roll(n_edge, 1, axis=0); n2 = n_edge              # edges before / after node i
    e1 = np.roll(e_out, 1, axis=0)
    turn = e1[:, 0] * e_out[:, 1] - e1[:, 1] * e_out[:, 0]   # > 0 convex corner (left turn)
    bis = n1 + n2
    miter = bis / (1.0 + (n1 * n2).sum(1))[:, None]          # offsets every edge by w exactly
    rnd = bis / np.linalg.norm(bis, axis=1, keepdims=True)   # unit length (rounded corner)
    cr = float(corner_round)
    # straight rim: the miter (= the edge normal); convex corners: rounded .. sharp; concave
    # corners (notch roof): the unit bisector (a miter of length sqrt 2 w would cross the
    # next ray when w is about one cell)
    d = np.where((turn > 1e-9)[:, None], cr * rnd + (1 - cr) * miter,
                 np.where((turn < -1e-9)[:, None], rnd, miter)) * w
    # the outline's turn at a concave corner is relaxed by a few sweeps of Laplacian smoothing
    # along the outer loop (the corner ray and its neighbours' rays would make reflex cells)
    O = P + d
    conc = np.flatnonzero(turn < -1e-9)
    if len(conc):
        near = np.zeros(len(P), bool)
        for i in conc:
            near[(i + np.arange(-2, 3)) % len(P)] = True
        for _ in range(8):
            avg = 0.5 * (np.roll(O, 1, axis=0) + np.roll(O, -1, axis=0))
            O[near] = 0.5 * O[near] + 0.5 * avg[near]
    all_pts = [pts]; quads = [q]; rows = [np.zeros(len(q), int)]
    prev = loop; k = len(loop); n = len(pts)
    for j in range(1, n_ring + 1):
        new = np.arange(n, n + k)
        all_pts.append(P + (O - P) * (j / n_ring))
        nxt = np.roll(np.arange(k), -1)
        quads.append(np.column_stack([prev, new, new[nxt], prev[nxt]]))
        rows.append(np.full(k, j))
        prev = new; n += k
    return np.concatenate(all_pts), np.concatenate(quads), np.concatenate(rows)


def _sheet_ring_template(name, radius, width_ml, arc_deg, thickness, n_arc, n_ml, n_layers,
                         notch_ml, notch_arc_deg, centre, n_ring, ring_width, corner_round):
    """Hex sheet from the 2D ring mesh of :func:`_sheet_ring_2d` swept through the thickness
    around the lateral axis (deep face at ``radius``)."""
    rm = radius + 0.5 * thickness   # arc-length parameter measured at the mid-surface
    a_hi = np.deg2rad(60.0); a_lo = np.deg2rad(60.0 - arc_deg)
    s_roof = rm * np.deg2rad(60.0 - arc_deg + notch_arc_deg) if notch_ml > 0 and \
        notch_arc_deg > 0 else None
    pts, q, rows = _sheet_ring_2d(rm * a_lo, rm * a_hi, width_ml, s_roof, notch_ml, n_arc, n_ml,
                                  ring_width, n_ring, corner_round)
    th = pts[:, 0] / rm
    n2 = len(pts)
    layers = []
    for k in range(n_layers + 1):
        r = radius + thickness * k / n_layers
        layers.append(np.column_stack([r * np.cos(th), r * np.sin(th), pts[:, 1]]))
    nodes = np.concatenate(layers) + np.asarray(centre, float)
    el = np.concatenate([np.column_stack([q + k * n2, q + (k + 1) * n2])
                         for k in range(n_layers)])
    ring_rows = np.tile(rows, n_layers)
    return nodes, el, ring_rows


def sheet_template(name: str, radius: float, width_ml: float, arc_deg: float, thickness: float,
                   n_arc: int, n_ml: int, n_layers: int, notch_ml: float = 0.0,
                   notch_arc_deg: float = 0.0, centre=(0.0, 0.0, 0.0), trochlea_taper_ml: float = 0.0,
                   trochlea_taper_deg: float = 60.0, n_ring: int = 0, ring_width: float = 0.0,
                   corner_round: float = 1.0) -> HexTemplate:
    """Curved cartilage sheet around the lateral (z) axis: articular face at ``radius +
    thickness``, deep face at ``radius``; the arc starts anteriorly-superiorly (trochlea) and
    runs over the distal to the posterior side.  ``notch_ml`` > 0 removes the central
    ``notch_ml`` mm (medial-lateral) over the last ``notch_arc_deg`` degrees of the arc, giving
    the U shape of femoral cartilage (two condyles).

    ``trochlea_taper_ml`` > 0 [mm] narrows the sheet toward the trochlear end: over the first
    ``trochlea_taper_deg`` degrees of the arc the medial-lateral half-width shrinks by
    ``trochlea_taper_ml`` x u^2 (u = 0 where the taper starts, 1 at the end), every column
    scaled alike (same elements and topology).  The corners of the trochlear end are then
    obtuse instead of square, as the trochlear cartilage narrows superiorly, so a morph does
    not have to fold square corners into a rounded outline.

    ``n_ring`` > 0: the structured grid (``n_arc`` x ``n_ml`` cells, notch cut out) is the core,
    inset by ``ring_width`` [mm] on every side, and ``n_ring`` rows of cells run around its
    whole boundary (an O-grid-like ring; ``ring_width`` = their total width), so the rim has no
    grid corner: a corner cell mapped onto a smooth outline has a ~180 deg angle (scaled
    Jacobian ~0), whereas a rim node of the ring is shared by two cells of ~90 deg each.  The
    core's convex corners become interior nodes of valence 3 (their ring rays along the
    bisector, length ``ring_width`` x (``corner_round`` x 1 + (1 - ``corner_round``) x sqrt 2):
    1 = rounded, 0 = sharp outline corner), the notch's concave corners valence 5.  The sheet's
    outline (arc, width, notch) stays that of ``arc_deg`` / ``width_ml`` / ``notch_*``; the
    taper is not available with a ring.
    """
    if not 0.0 <= trochlea_taper_ml < width_ml / 2:
        raise MeshError(f"template {name}: trochlea_taper_ml={trochlea_taper_ml}, expected "
                        f"0 <= value < width_ml / 2 = {width_ml / 2}")
    if trochlea_taper_ml > 0 and not 0.0 < trochlea_taper_deg <= arc_deg - notch_arc_deg:
        raise MeshError(f"template {name}: trochlea_taper_deg={trochlea_taper_deg}, expected "
                        f"0 < value <= arc_deg - notch_arc_deg = {arc_deg - notch_arc_deg}")
    if n_layers < 2:
        raise MeshError(f"template {name}: n_layers={n_layers}, expected >= 2")
    if n_ring < 0 or (n_ring > 0 and (ring_width <= 0 or trochlea_taper_ml > 0
                                       or not 0.0 <= corner_round <= 1.0)):
        raise MeshError(f"template {name}: n_ring={n_ring} needs ring_width > 0 (got "
                        f"{ring_width}), corner_round in [0, 1] (got {corner_round}) and no "
                        f"trochlea taper")
    ctr = np.asarray(centre, float)
    if n_ring > 0:
        nodes, elements, ring_rows = _sheet_ring_template(
            name, radius, width_ml, arc_deg, thickness, n_arc, n_ml, n_layers, notch_ml,
            notch_arc_deg, centre, n_ring, ring_width, corner_round)
        return _finish_sheet(name, nodes, elements, ctr, dict(
            radius=radius, width_ml=width_ml, arc_deg=arc_deg, thickness=thickness, n_arc=n_arc,
            n_ml=n_ml, n_layers=n_layers, notch_ml=notch_ml, notch_arc_deg=notch_arc_deg,
            centre=list(map(float, centre)), trochlea_taper_ml=0.0,
            trochlea_taper_deg=float(trochlea_taper_deg), n_ring=int(n_ring),
            ring_width=float(ring_width), corner_round=float(corner_round)))
    # arc angle measured in the x-y plane from +x (anterior) going to -y (distal) to -x
    th = np.deg2rad(np.linspace(60.0, 60.0 - arc_deg, n_arc + 1))
    zz = np.linspace(-width_ml / 2, width_ml / 2, n_ml + 1)
    ww = np.linspace(0, 1, n_layers + 1)
    pts = np.empty((n_layers + 1, n_ml + 1, n_arc + 1, 3))
    # medial-lateral scale of each arc row (1 = full width; narrower toward the trochlear end)
    u = np.clip((np.rad2deg(th) - (60.0 - trochlea_taper_deg)) / trochlea_taper_deg, 0.0, 1.0)
    sml = 1.0 - (trochlea_taper_ml / (width_ml / 2)) * u ** 2
    for k, w in enumerate(ww):
        r = radius + thickness * w
        pts[k, :, :, 0] = r * np.cos(th)[None, :]
        pts[k, :, :, 1] = r * np.sin(th)[None, :]
        pts[k, :, :, 2] = zz[:, None] * sml[None, :]
    pts += np.asarray(centre, float)
    nodes = pts.reshape(-1, 3)
    elements = _grid_elements((n_arc, n_ml, n_layers))
    if notch_ml > 0 and notch_arc_deg > 0:
        ec = nodes[elements].mean(axis=1) - np.asarray(centre, float)
        ang = np.rad2deg(np.arctan2(ec[:, 1], ec[:, 0]))
        ang = np.where(ang > 60.0 + 1e-9, ang - 360.0, ang)  # unwrapped: the arc runs 60 -> 60-arc
        keep = ~((np.abs(ec[:, 2]) < notch_ml / 2) & (ang < 60.0 - arc_deg + notch_arc_deg))
        elements = elements[keep]
        used, inv = np.unique(elements, return_inverse=True)
        nodes = nodes[used]; elements = inv.reshape(-1, 8)
    params = dict(radius=radius, width_ml=width_ml, arc_deg=arc_deg, thickness=thickness,
                  n_arc=n_arc, n_ml=n_ml, n_layers=n_layers, notch_ml=notch_ml,
                  notch_arc_deg=notch_arc_deg, centre=list(map(float, centre)),
                  trochlea_taper_ml=float(trochlea_taper_ml),
                  trochlea_taper_deg=float(trochlea_taper_deg))
    return _finish_sheet(name, nodes, elements, ctr, params)


def _finish_sheet(name, nodes, elements, ctr, params) -> HexTemplate:
    """Face labels (radial normal: articular out, deep in, else side) and thickness axes."""

    def classify(c, n):
        rad = c - ctr; rad[:, 2] = 0; rad /= np.linalg.norm(rad, axis=1, keepdims=True)
        d = (n * rad).sum(1)
        return np.where(d > 0.7, "articular", np.where(d < -0.7, "deep", "side"))

    def axes_fn(nd, el):
        c = nd[el].mean(1) - ctr
        rad = c.copy(); rad[:, 2] = 0
        hint = np.tile([0, 0, 1.0], (len(el), 1))
        return _frame_axes(rad, hint)

    return _finish(name, "sheet", nodes, elements, axes_fn, classify, params)


# --------------------------------------------------------------------------- file IO
def sets_to_arrays(n_nodes: int, elements: np.ndarray, node_sets, element_sets, surfaces):
    """Sets as VTU data arrays: (point_data, cell_data) dicts of int8 masks."""
    pd, cd = {}, {}
    for k, v in node_sets.items():
        m = np.zeros(n_nodes, np.int8); m[v] = 1; pd[f"set_{k}"] = m
    for k, v in element_sets.items():
        m = np.zeros(len(elements), np.int8); m[v] = 1; cd[f"eset_{k}"] = m
    for k, v in surfaces.items():
        m = np.zeros(len(elements), np.int8)
        np.bitwise_or.at(m, v[:, 0], (1 << v[:, 1]).astype(np.int8))
        cd[f"surf_{k}"] = m
    return pd, cd


def arrays_to_sets(point_data, cell_data):
    """Inverse of :func:`sets_to_arrays`: (node_sets, element_sets, surfaces)."""
    ns = {k[4:]: np.flatnonzero(np.asarray(v).ravel()) for k, v in point_data.items()
          if k.startswith("set_")}
    es = {k[5:]: np.flatnonzero(np.asarray(v).ravel()) for k, v in cell_data.items()
          if k.startswith("eset_")}
    sf = {}
    for k, v in cell_data.items():
        if k.startswith("surf_"):
            v = np.asarray(v).ravel().astype(np.int64)
            rows = [(e, f) for f in range(6) for e in np.flatnonzero(v & (1 << f))]
            sf[k[5:]] = np.array(sorted(rows), dtype=np.int64).reshape(-1, 2)
    return ns, es, sf


def write_template(t: HexTemplate, path: str | Path) -> None:
    """Write a template as ``path`` (.vtu) plus ``path.with_suffix('.json')`` (metadata)."""
    import meshio
    from kneeprep.io_util import atomic_path, write_json_atomic
    path = Path(path)
    pd, cd = sets_to_arrays(len(t.nodes), t.elements, t.node_sets, t.element_sets, t.surfaces)
    for i in range(3):
        cd[f"axis{i + 1}"] = t.element_axes[:, i, :]
    mesh = meshio.Mesh(t.nodes, [("hexahedron", t.elements)], point_data=pd,
                       cell_data={k: [v] for k, v in cd.items()})
    with atomic_path(path) as tmp:
        meshio.write(tmp, mesh, file_format="vtu", binary=True)
    write_json_atomic(path.with_suffix(".json"), dict(
        name=t.name, kind=t.kind, side=t.side, face_parts=list(t.face_parts),
        frame="template frame of a right knee: x anterior, y superior, z lateral; mm",
        params=t.params, n_nodes=len(t.nodes), n_elements=len(t.elements)))


def read_template(path: str | Path) -> HexTemplate:
    """Read a template written by :func:`write_template`."""
    import meshio
    path = Path(path)
    meta_path = path.with_suffix(".json")
    if not path.exists() or not meta_path.exists():
        raise MeshError(f"template {path}: file or its metadata {meta_path.name} is missing")
    m = meshio.read(path)
    el = m.get_cells_type("hexahedron")
    if len(el) == 0:
        raise MeshError(f"template {path}: no hexahedron cells")
    meta = json.loads(meta_path.read_text())
    cd = {k: v[0] for k, v in m.cell_data.items()}
    ns, es, sf = arrays_to_sets(m.point_data, cd)
    axes = np.stack([cd[f"axis{i + 1}"] for i in range(3)], axis=1)
    return HexTemplate(meta["name"], meta["kind"], np.asarray(m.points, float), el.astype(np.int64),
                       axes, ns, es, sf, tuple(meta["face_parts"]), meta["side"], meta["params"])


def templates_dir() -> Path:
    """The project's templates/ folder (next to the kneeprep package)."""
    return Path(__file__).resolve().parents[2] / "templates"


def load_template(structure: str, directory: str | Path | None = None) -> HexTemplate:
    """The stored template of ``structure`` (a kneeprep.structures name)."""
    d = Path(directory) if directory is not None else templates_dir()
    p = d / f"{structure}.vtu"
    if not p.exists():
        raise MeshError(f"no template for structure {structure!r}: {p} does not exist "
                        f"(run templates/generate_templates.py)")
    return read_template(p)


#: Suffix of a plate template made for OPEN articular sheets (a finer rim ring for the thinner
#: rim trim an open sheet allows; ``morph_template(..., open_template=)``).
OPEN_SUFFIX = "_open"


def load_open_template(structure: str, directory: str | Path | None = None) -> HexTemplate | None:
    """The stored open-sheet variant ``<structure>_open`` of a plate template, or None when the
    templates folder has none (the structure's own template is then used on open sheets too)."""
    d = Path(directory) if directory is not None else templates_dir()
    p = d / f"{structure}{OPEN_SUFFIX}.vtu"
    if not p.exists():
        return None
    t = read_template(p)
    if t.kind != "plate":
        raise MeshError(f"{p}: an open-sheet template must be a plate template, got {t.kind!r}")
    return t

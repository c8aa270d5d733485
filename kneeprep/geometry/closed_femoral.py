"""The femoral sheet template's faces laid out again on a CLOSED femoral target.

On a closed cartilage target (a label map's surface: pyMSKT, the sample specimen) the column
fit places the template's top face by closest-point projection onto the target's articular
part and smooths it there.  Closest points of nodes that lie off a narrowing part land on its
boundary, so several nodes end on the same boundary point (in-plane edges of 0-0.03 mm right
after the projection, which the smoothing with re-projection never undoes; measured in
docs/meshing.md, section "Session 6: closed femoral cartilage, collapsed in-plane edges").
Here the articular part is cut out as an open sheet (its largest piece without bow-tie
vertices, holes closed by fans) and the top face is placed by the same disk map with the sheet
metric as the open lenhart2015 sheet (:func:`kneeprep.geometry.param2d.map_face_onto_sheet`):
a one-to-one placement with the rim on the sheet's boundary, so no two nodes share a point.
The deep face is laid out the same way on the target's deep part (``CLOSED_DEEP_MAP``).
Narrow peninsulas of both parts (the lateral trochlear hook of a label map's cartilage, which
the harmonic map squeezes into a fan of poor elements) are cut off at their neck first
(:func:`cut_peninsulas`, ``CLOSED_PENINSULA_RADIUS``): the mesh leaves them out.
Switched by ``MeshParams.closed_sheet_relayout``; the hooks are in
:meth:`kneeprep.geometry.morph._ColumnFit.fit`.
"""
from __future__ import annotations

import numpy as np

#: The deep face of a closed femoral target is laid out the same way on the target's deep part
#: (its largest clean piece; template nodes started at the deep points closest to their top
#: nodes, rim correspondence spaced by the template's deep rim).  False = closest-point sliding
#: (with the articular face mapped: sample min SJ 0.010, p1 0.069, 2 deep edges < 0.2 mm right
#: after the fit, 2 elements still inverted after the first untangling).
CLOSED_DEEP_MAP = True
#: The deep face of a closed femoral target placed in the articular face's own layout
#: (:func:`deep_in_top_disk`): every deep-part vertex gets the disk position of its closest
#: point on the articular sheet, and each deep node takes the deep point at its top node's
#: disk position, so both faces share one parametrisation (no second disk map, columns under
#: their top nodes).  Takes precedence over CLOSED_DEEP_MAP.  Off: the column lean at the fit
#: drops from a median 25 / 33 deg to 4 / 6 deg (sample / pyMSKT), but the elements are no
#: better (SJ < 0.3: 78 -> 78 / 32 -> 56; min SJ 0.110 -> 0.065 / 0.179 -> 0.043, volume
#: -1.7 -> -2.0 % / -0.7 -> -1.4 %), and with the peninsula cut it is worse (the deep part's
#: rim line keeps its hook: max 2.8 / 3.3 mm); docs/meshing.md, session 7 (S7-H3).
CLOSED_DEEP_SHARED = False
#: With CLOSED_DEEP_SHARED: the deep rim nodes moved onto the deep part's rim line (closest
#: point of their located deep point).
CLOSED_DEEP_RIM_SNAP = True
#: Rim spacing-ratio smoothing [rim segments] and metric re-solves of both faces' disk maps
#: (param2d.rim_correspondence / metric_relax), as the open sheet's morph.SHEET_RIM_DENSITY_SIGMA
#: and SHEET_METRIC_ITERATIONS.
CLOSED_DENSITY_SIGMA = 4.0
CLOSED_METRIC_ITERATIONS = 3
#: Aspect-ratio scale a of the local optimisation's score min(SJ, a / AR, 1.5 h / longest edge)
#: for the femoral sheet on a closed target (the open sheet uses morph.SHEET_OPT_AR_SCALE, 10):
#: with both faces mapped, a = 5 / 10 / 20: pyMSKT min SJ 0.179 / 0.007 / 0.007, AR 27 / 40 /
#: 64; sample 0.110 / 0.109 / 0.106, AR 42 / 92 / 123 (session 6).  With the peninsula cut
#: (CLOSED_PENINSULA_RADIUS 2.5; session 7), a = 4 / 5 / 6 / 7 (min SJ / p1 / AR / max mm):
#: pyMSKT 0.311 / 0.407 / 13.6 / 0.78; 0.260 / 0.354 / 19.7 / 1.02; 0.275 / 0.403 / 19.1 /
#: 0.74; 0.263 / 0.393 / 23.3 / 0.71; sample 0.241 / 0.374 / 18.4 / 0.58; 0.208 / 0.445 / 25.0
#: / 0.51; 0.398 / 0.501 / 13.2 / 0.57; 0.326 / 0.489 / 24.4 / 0.58 (unmet 3+4 / 4+4 / 4+2 /
#: 4+3; under noise, seeds 0-2: a = 5 4 4 3 + 4 4 4, a = 6 4 4 3 + 4 4 4, a = 7 4 4 4 + 4 4 4).
CLOSED_OPT_AR_SCALE = 6.0
#: Peninsulas of the articular and deep parts narrower than 2 x this radius [mm] whose area is
#: at least CLOSED_PENINSULA_MIN_AREA [mm^2] are cut off at their neck before the disk maps
#: (:func:`cut_peninsulas`; 0 = off): the lateral trochlear hook of the label-map targets (3-4
#: mm wide, ~10 mm long), which the harmonic map squeezed into a fan at the bay beside it (89 /
#: 100 % of the sample / pyMSKT elements with SJ < 0.3 and the > 1 mm maxima were there).
#: Radius 0 / 2.0 / 2.25 / 2.5 / 2.75 / 3.0 (min SJ / p1 / AR / max mm): sample 0.110 / 0.196 /
#: 42 / 1.16; 0.079 / 0.224 / 40 / 1.25 (the deep part's hook not cut); 0.048 / 0.424 / 46 /
#: 0.66; 0.208 / 0.445 / 25 / 0.51; 0.127 / 0.348 / 21 / 0.68; 0.043 / 0.347 / 69 / 0.76;
#: pyMSKT 0.179 / 0.303 / 27 / 1.35; -; 0.141 / 0.398 / 14.5 / 0.70; 0.260 / 0.354 / 19.7 / 1.02;
#: 0.251 / 0.393 / 15.9 / 0.74; 0.204 / 0.352 / 17.0 / 0.78 (docs/meshing.md, S7-H3).  Minimum
#: area 2 / 4 mm^2 (radius 2.5, sample): min SJ 0.067 / 0.076.
CLOSED_PENINSULA_RADIUS = 2.5
CLOSED_PENINSULA_MIN_AREA = 8.0


def _outer_rim(s):
    """Polyline of the longest boundary loop of a sheet ``s`` (morph.Surface)."""
    from kneeprep.geometry.morph import Polyline
    from kneeprep.geometry.param2d import _loops_from_edges
    loops = _loops_from_edges(s.boundary_edges())
    length = [np.linalg.norm(s.v[np.roll(lp, -1)] - s.v[lp], axis=1).sum() for lp in loops]
    lp = loops[int(np.argmax(length))]
    return Polyline(s.v[lp], s.v[np.roll(lp, -1)])


def cut_peninsulas(s, radius: float, min_area: float):
    """The sheet ``s`` (morph.Surface, a disk with holes) without its peninsulas: faces that a
    morphological opening of radius ``radius`` [mm] removes (faces by centroid, distances to
    the outer boundary loop; the opening keeps the faces within ``radius`` of a face at least
    ``radius`` inside), grouped into edge-connected pieces; only pieces of at least
    ``min_area`` [mm^2] are cut off (small teeth of a label map's outline stay).  Returns
    (sheet, info) with the largest clean piece of the rest; the sheet unchanged when nothing
    is cut or the cut would leave less than 80 % of its area."""
    import scipy.sparse as sp
    import scipy.sparse.csgraph as cg
    from scipy.spatial import cKDTree
    from kneeprep.geometry.morph import _clean_sheet, _face_edges
    info = dict(radius_mm=float(radius), pieces_cut=0, area_cut_mm2=0.0)
    if radius <= 0 or len(s.f) < 3:
        return s, info
    d = _outer_rim(s).closest(s.centroid)[1]
    core = d >= radius
    if not core.any():
        return s, info
    dk = cKDTree(s.centroid[core]).query(s.centroid, distance_upper_bound=radius * 1.0001)[0]
    gone = ~np.isfinite(dk)
    if not gone.any():
        return s, info
    _, fa, fb = _face_edges(s.f)
    both = gone[fa] & gone[fb]
    n = len(s.f)
    g = sp.coo_matrix((np.ones(both.sum()), (fa[both], fb[both])), shape=(n, n))
    _, lab = cg.connected_components(g, directed=False)
    tri_a = 0.5 * np.linalg.norm(np.cross(s.v[s.f[:, 1]] - s.v[s.f[:, 0]],
                                          s.v[s.f[:, 2]] - s.v[s.f[:, 0]]), axis=1)
    area = np.bincount(lab[gone], weights=tri_a[gone], minlength=lab.max() + 1)
    big = np.flatnonzero(area >= min_area)
    drop = gone & np.isin(lab, big)
    if not drop.any() or tri_a[drop].sum() > 0.2 * tri_a.sum():
        return s, info
    out = _clean_sheet(s.subset(~drop))
    info.update(pieces_cut=int(len(big)), area_cut_mm2=float(tri_a[drop].sum()))
    return out, info



def peninsula_warning(relayout: dict, name: str) -> str | None:
    """The report warning for the peninsulas :func:`cut_peninsulas` cut off the articular and
    deep parts (``relayout`` = the fit's ``closed_relayout`` info, the morph's ``sheet_map``),
    or None when nothing was cut: the mesh leaves that cartilage out."""
    parts = []
    for label, info in (("articular", relayout), ("deep", relayout.get("deep") or {})):
        cut = info.get("peninsulas") or {}
        if cut.get("pieces_cut"):
            parts.append(f"{cut['pieces_cut']} of the {label} part ({cut['area_cut_mm2']:.0f} "
                         f"mm^2)")
    if not parts:
        return None
    return (f"{name}: narrow peninsula(s) of the target left out of the mesh: "
            f"{' and '.join(parts)}, narrower than 2 x {CLOSED_PENINSULA_RADIUS:g} mm "
            f"(kneeprep.geometry.closed_femoral.CLOSED_PENINSULA_RADIUS; 0 keeps them, with "
            f"poorer elements there); the volume is still measured against the whole target")

def articular_sheet(top_surf):
    """The largest clean piece (edge-connected, no bow-tie vertex) of a closed target's
    articular part ``top_surf`` (a :class:`kneeprep.geometry.morph.Surface`); None when it has
    fewer than half the part's faces or no boundary (then the caller keeps the sliding)."""
    from kneeprep.geometry.morph import _clean_sheet
    s = _clean_sheet(top_surf)
    if len(s.f) < 0.5 * len(top_surf.f) or len(s.boundary_edges()) < 3:
        return None
    return s


def map_face_uv(sheet_v, sheet_f, X, quads, density_sigma: float, metric_iterations: int,
                X_ref=None):
    """:func:`kneeprep.geometry.param2d.map_face_onto_sheet` (same steps, same result) that
    also returns the layout: (positions (n, 3), info, layout) with layout = dict(v, f: the sheet
    with its holes closed by fans; uv_t (nv, 2): its disk map; uv_q (n, 2): the face nodes'
    disk positions (rows of nodes not in ``quads`` unused))."""
    from kneeprep.geometry import param2d as P2
    sheet_v, sheet_f, n_holes = P2.fill_holes_fan(sheet_v, sheet_f)
    loop_t = P2.boundary_loop(sheet_f, sheet_v)
    rim = P2.boundary_loop(quads, X)
    s_rim, info = P2.rim_correspondence(X[rim], sheet_v[loop_t], density_sigma=density_sigma,
                                        rim_ref=None if X_ref is None else X_ref[rim])
    uv_t = P2.disk_map(sheet_v, sheet_f, loop_t, P2._cum_length(sheet_v[loop_t]))
    tri = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    uv_q = P2.disk_map(X, tri, rim, s_rim)
    nodes = np.unique(quads)
    if metric_iterations > 0:
        e = np.concatenate([quads[:, [k, (k + 1) % 4]] for k in range(4)])
        e = np.unique(np.sort(e, axis=1), axis=0)
        fixed = np.ones(len(X), bool); fixed[nodes] = False; fixed[rim] = True
        uv_q = P2.metric_relax(uv_t, sheet_v, sheet_f, uv_q, e, fixed, metric_iterations)
    fi, bary, score = P2.locate(uv_t, sheet_f, uv_q[nodes])
    out = X.copy()
    out[nodes] = np.einsum("pk,pkd->pd", bary, sheet_v[sheet_f[fi]])
    info.update(n_outside=int((score < -1e-9).sum()), n_holes_filled=n_holes)
    return out, info, dict(v=sheet_v, f=sheet_f, uv_t=uv_t, uv_q=uv_q)


def deep_in_top_disk(layout: dict, deep, uv_nodes: np.ndarray):
    """Deep points (k, 3) [mm] of a closed target's deep part ``deep`` (morph.Surface) at the
    disk positions ``uv_nodes`` (k, 2) of the articular sheet's layout (:func:`map_face_uv`):
    each deep vertex takes the disk position of its closest point on the articular sheet
    (barycentric in the sheet's disk map), which lays the deep part out in the articular disk;
    a node's deep point is the barycentric point of the deep triangle holding its disk
    position (:func:`kneeprep.geometry.param2d.locate`; outside every triangle: the nearest
    one, clamped).  Returns (points (k, 3), info)."""
    from kneeprep.geometry import param2d as P2
    from kneeprep.geometry.morph import Surface, _barycentric
    sh = Surface(layout["v"], layout["f"])
    q, _, fi = sh.closest(deep.v, exact=True)
    tri = sh.v[sh.f[fi]]
    lam = _barycentric(q, tri[:, 0], tri[:, 1], tri[:, 2])
    uv_d = np.einsum("pk,pkd->pd", lam, layout["uv_t"][sh.f[fi]])
    dfi, bary, score = P2.locate(uv_d, deep.f, uv_nodes)
    pts = np.einsum("pk,pkd->pd", bary, deep.v[deep.f[dfi]])
    return pts, dict(n_outside=int((score < -1e-9).sum()))


def place_face_on_part(X: np.ndarray, quads: np.ndarray, top_surf, X_ref: np.ndarray | None,
                      density_sigma: float, metric_iterations: int, sheet=None):
    """Positions (n, 3) of the nodes of the face ``quads`` (q, 4) into X (n, 3) [mm] laid out
    on a part ``top_surf`` (articular or deep) of a closed target by the disk map
    (:func:`kneeprep.geometry.param2d.map_face_onto_sheet`, rim correspondence spaced by
    ``X_ref``'s rim, its spacing ratio smoothed over ``density_sigma`` rim segments,
    ``metric_iterations`` metric re-solves).  Returns (positions (n, 3), info dict) or
    (None, info) when the part gives no usable sheet."""
    from kneeprep.geometry.param2d import map_face_onto_sheet
    s = articular_sheet(top_surf) if sheet is None else sheet
    if s is None:
        return None, dict(skipped="the articular part has no clean sheet piece")
    Y, info = map_face_onto_sheet(s.v, s.f, X, quads, density_sigma=density_sigma,
                                  metric_iterations=metric_iterations, X_ref=X_ref)
    if not np.isfinite(Y).all():  # a degenerate part (singular map): keep the sliding
        return None, dict(skipped="the disk map of the part is not finite")
    info.update(sheet_faces=int(len(s.f)), part_faces=int(len(top_surf.f)))
    return Y, info


def _part_sheet(cf, key: str):
    """(sheet, cut info) of the column fit's articular (``key`` "top") or deep ("bottom") part:
    None, None without CLOSED_PENINSULA_RADIUS (place_face_on_part cleans the part itself);
    else the part's clean sheet with its peninsulas cut off, which then also replaces the
    part and its rim line for the sliding after the fit (cf.top_surf / top_rim, bot_surf /
    bot_rim), so nodes at the cut are not drawn back into the peninsula."""
    if CLOSED_PENINSULA_RADIUS <= 0:
        return None, None
    from kneeprep.geometry.morph import Polyline
    part = cf.top_surf if key == "top" else cf.bot_surf
    s = articular_sheet(part)
    if s is None:
        return None, None
    s2, cut = cut_peninsulas(s, CLOSED_PENINSULA_RADIUS, CLOSED_PENINSULA_MIN_AREA)
    if cut["pieces_cut"]:
        be = s2.boundary_edges()
        rim = Polyline(s2.v[be[:, 0]], s2.v[be[:, 1]])
        if key == "top":
            cf.top_surf, cf.top_rim = s2, rim
        else:
            cf.bot_surf, cf.bot_rim = s2, rim
    return s2, cut


def fit_top_closed(cf, X: np.ndarray):
    """Hook of :meth:`kneeprep.geometry.morph._ColumnFit.fit` for the femoral sheet template on
    a closed target: the top-face node positions (k, 3) in the order of ``cf.cols[:, -1]``, or
    None (keep the sliding) when the articular part gives no sheet.  Records the map's info in
    ``cf.closed_relayout``."""
    from kneeprep.geometry import morph as M
    top = M.TOP_BOTTOM[cf.t.kind][0]
    T = cf.cols[:, -1]
    sheet, cut = _part_sheet(cf, "top")
    X_ref = cf.topo.X0 if M.SHEET_RIM_TEMPLATE_SPACING else None
    if CLOSED_DEEP_SHARED:
        s = articular_sheet(cf.top_surf) if sheet is None else sheet
        if s is None:
            Y, info = None, dict(skipped="the articular part has no clean sheet piece")
        else:
            Y, info, cf.closed_layout = map_face_uv(s.v, s.f, X, cf.topo.faces[top],
                                                    CLOSED_DENSITY_SIGMA,
                                                    CLOSED_METRIC_ITERATIONS, X_ref)
            if not np.isfinite(Y).all():
                Y, info = None, dict(skipped="the disk map of the part is not finite")
            else:
                info.update(sheet_faces=int(len(s.f)), part_faces=int(len(cf.top_surf.f)))
    else:
        Y, info = place_face_on_part(X, cf.topo.faces[top], cf.top_surf, X_ref,
                                     CLOSED_DENSITY_SIGMA, CLOSED_METRIC_ITERATIONS, sheet=sheet)
    if cut is not None:
        info["peninsulas"] = cut
    cf.closed_relayout.update(info)
    cf.map_info = cf.closed_relayout  # reported as the morph's sheet_map
    if Y is None:
        return None
    return Y[T]


def fit_bottom_closed(cf, X: np.ndarray, P: np.ndarray):
    """Hook of :meth:`kneeprep.geometry.morph._ColumnFit.fit` for the deep face of the femoral
    sheet template on a closed target (``CLOSED_DEEP_MAP``): the deep node positions (k, 3) in
    the order of ``cf.cols[:, 0]`` laid out on the target's deep part ``cf.bot_surf`` by
    :func:`place_face_on_part`, each started at the deep point closest to its top node in P
    (k, 3); None (keep the sliding) when the switch is off or the part gives no sheet."""
    from kneeprep.geometry import morph as M
    T = cf.cols[:, -1]; B = cf.cols[:, 0]
    lay = getattr(cf, "closed_layout", None)
    if CLOSED_DEEP_SHARED and lay is not None:
        deep = articular_sheet(cf.bot_surf) or cf.bot_surf
        D, info = deep_in_top_disk(lay, deep, lay["uv_q"][T])
        rim = cf.rim_col
        if CLOSED_DEEP_RIM_SNAP and rim.any():
            D[rim] = cf.bot_rim.closest(D[rim])[0]
        cf.closed_relayout["deep"] = dict(info, shared_layout=True)
        return D
    if not CLOSED_DEEP_MAP:
        return None
    bot = M.TOP_BOTTOM[cf.t.kind][1]
    Xd = X.copy(); Xd[T] = P
    Xd[B] = cf.bot_surf.closest(P)[0]
    sheet, cut = _part_sheet(cf, "bottom")
    Y, info = place_face_on_part(Xd, cf.topo.faces[bot], cf.bot_surf,
                                cf.topo.X0 if M.SHEET_RIM_TEMPLATE_SPACING else None,
                                CLOSED_DENSITY_SIGMA, CLOSED_METRIC_ITERATIONS, sheet=sheet)
    if cut is not None:
        info["peninsulas"] = cut
    cf.closed_relayout["deep"] = info
    return None if Y is None else Y[B]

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
Developer options (off, session 8): a face's disk layout relaxed on the sheet in 3D
(:func:`relax_face_in_disk`, ``CLOSED_FACE_RELAX_SWEEPS``), and the deep face's layout pulled
under the top nodes away from the rim (``CLOSED_DEEP_PULL``: the two disk maps put deep nodes
up to 2-3 mm beside their top nodes, the columns lean).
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
#: rim line keeps its hook: max 2.8 / 3.3 mm); docs/meshing.md, session 7 (S7-H3).  Since
#: session 8 the deep part's peninsulas are cut here too: pyMSKT min SJ 0.251, p1 0.369, AR 18.0,
#: max 1.06 mm (S8-H2).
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
#: Sweeps of :func:`relax_face_in_disk` applied to both faces' disk layouts (0 = off): each
#: face node pulled CLOSED_FACE_RELAX_OMEGA of the way to its neighbours' mean on the sheet in
#: 3D (moves of at most CLOSED_FACE_RELAX_STEP mm a sweep), moving in the sheet's disk map,
#: guarded by the quads' 3D corners (CLOSED_FACE_RELAX_GUARD).  Off: pyMSKT 10 / 40 sweeps min SJ
#: 0.275 -> 0.287 / 0.255, p1 0.403 -> 0.427 / 0.382, AR 19.1 -> 20.3 / 14.4 (the medial lower
#: trochlea keeps 61 / 80 elements below SJ 0.5: its elements lean, their faces are fine;
#: docs/meshing.md, session 8, S8-H2).
CLOSED_FACE_RELAX_SWEEPS = 0
CLOSED_FACE_RELAX_OMEGA = 0.5
CLOSED_FACE_RELAX_GUARD = 0.5
CLOSED_FACE_RELAX_STEP = 0.2
#: Weight beta in (0, 1] of the deep face's pull to the deep points closest to its top nodes
#: (0 = off): CLOSED_DEEP_PULL_SWEEPS sweeps of :func:`relax_face_in_disk` on the deep part's
#: own disk layout, goal (1 - w) x the neighbours' mean + w x that point, w ramping from 0 at
#: CLOSED_DEEP_PULL_FROM edges from the rim to beta at CLOSED_DEEP_PULL_TO edges
#: (:func:`deep_pull_weights`; the rim itself held on the deep rim line), corner guard
#: CLOSED_DEEP_PULL_GUARD (0: only quads turning over are refused; 0.5 undid the pull where it
#: was needed).  The two disk maps put a deep node up to 3 cells (2-3 mm) beside its top node
#: (pyMSKT medial lower trochlea: 75 elements below SJ 0.5 with good faces, leaning 45-60 deg);
#: the pull takes the median tangential offset 1.08 -> 0.47 mm (pyMSKT), 0.83 -> 0.41 mm
#: (sample).  beta 1, ramp rows 1 to 4: pyMSKT 4 -> 3 unmet exact (min SJ 0.323 met, p1 0.469,
#: AR 18.3, max 0.66 mm), sample 2 -> 4 (min SJ 0.249, p1 0.457: shear of the ramp at the
#: medial rim and the trochlear end), noise seeds 0-2 pyMSKT 4 4 3 -> 4 4 4, sample 4 4 4 ->
#: 2 4 2; not adopted (docs/meshing.md, session 8, S8-H2, with the other ramps tried).
CLOSED_DEEP_PULL = 0.0
CLOSED_DEEP_PULL_SWEEPS = 30
CLOSED_DEEP_PULL_FROM = 1
CLOSED_DEEP_PULL_TO = 4
CLOSED_DEEP_PULL_GUARD = 0.0
#: The deep face's rim correspondence spaced by the deep points closest to the placed top rim
#: nodes instead of the undeformed template's rim (with the pull: noise rows worse, pyMSKT
#: 4 4 3 / sample 4 4 3 unmet against 4 4 4 / 2 4 2; session 8).  Off.
CLOSED_DEEP_RIM_FROM_TOP = False
#: Rim gap cap and rim band (rows, weight) of both faces' disk maps (param2d.map_face_onto_sheet
#: ``gap_cap`` / ``rim_band``; the open sheet's morph.SHEET_RIM_GAP_CAP 1.3 and
#: SHEET_METRIC_RIM_ROWS / _WEIGHT 2 / 2.0).  0 = off: with the band (2 rows, weight 2 / 4)
#: the pyMSKT fit has 69 / 84 inverted elements instead of 42 (the ring's deep rows squeezed
#: to 0.3-0.7 mm); the gap cap 1.3 alone 39 (session 8, fit only, not run further).
CLOSED_GAP_CAP = 0.0
CLOSED_RIM_BAND_ROWS = 0
CLOSED_RIM_BAND_WEIGHT = 2.0
#: Width [mean rim segments] of the circular Gaussian that low-passes both faces' anchored rim
#: correspondences (param2d.rim_correspondence ``anchor_sigma``; 0 = off).  Session 9 (S9-H2):
#: under 1e-3 mm vertex noise the rim nodes placed by the disk maps move a median 0.2-0.8 mm
#: (max 1.4-4.8 mm) against the exact surface; the number of anchors kept by 0-5 of 220,
#: the rim nodes follow the registered template rim (median 0.6-1.4 mm apart between seeds).
#: 8 segments: rim moves max 0.6-3.0 mm, but sample min SJ / p1 exact 0.398 / 0.501 -> 0.160 /
#: 0.351, seeds 0-2 0.012-0.107 / 0.30-0.36, pyMSKT exact 0.170 / 0.328 / AR 33.6 / 1.24 mm
#: (16 + 16 unmet over exact + 3 seeds against 14 + 15).  Replaying the exact run's rim
#: correspondence, fit input or whole fit output in the noisy runs leaves the spread as it is
#: (the local optimisation amplifies 1e-3 mm; docs/meshing.md, S9-H2).  Off.
CLOSED_ANCHOR_SIGMA = 0.0
#: Width [mm] of the Gaussian (in arc length) that smooths the parts' boundary loops before the
#: rim correspondence takes the rim nodes' closest loop points (param2d.rim_correspondence
#: ``loop_sigma``; 0 = off).  4 mm: anchors 188 -> 211-213 of 220 (sample), 153 -> 188-193
#: (pyMSKT); sample exact min SJ / p1 / AR 0.219 / 0.463 / 17.4 (4 unmet, 2 before), seeds 0-2
#: 3 4 4 unmet (4 4 4), pyMSKT 4 4 4 4 (4 4 4 3); S9-H2.  Off.
CLOSED_LOOP_SIGMA = 0.0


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
                X_ref=None, gap_cap: float = 0.0, rim_band=None, anchor_sigma: float = 0.0,
                loop_sigma: float = 0.0):
    """:func:`kneeprep.geometry.param2d.map_face_onto_sheet` that also returns the layout
    (``gap_cap``, ``rim_band``, ``anchor_sigma``, ``loop_sigma`` as there): (positions (n, 3),
    info, layout) with layout =
    dict(v, f: the sheet with its holes closed by fans; uv_t (nv, 2): its disk map; uv_q (n, 2):
    the face nodes' disk positions (rows of nodes not in ``quads`` unused))."""
    from kneeprep.geometry.param2d import map_face_onto_sheet
    return map_face_onto_sheet(sheet_v, sheet_f, X, quads, density_sigma=density_sigma,
                               metric_iterations=metric_iterations, X_ref=X_ref,
                               gap_cap=gap_cap, rim_band=rim_band, return_layout=True,
                               anchor_sigma=anchor_sigma, loop_sigma=loop_sigma)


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
                      density_sigma: float, metric_iterations: int, sheet=None, pull=None):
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
    band = (CLOSED_RIM_BAND_ROWS, CLOSED_RIM_BAND_WEIGHT) if CLOSED_RIM_BAND_ROWS > 0 else None
    if CLOSED_FACE_RELAX_SWEEPS > 0 or pull is not None:
        Y, info, lay = map_face_uv(s.v, s.f, X, quads, density_sigma, metric_iterations, X_ref,
                                   CLOSED_GAP_CAP, band, CLOSED_ANCHOR_SIGMA, CLOSED_LOOP_SIGMA)
        if pull is None:
            Y, info["relax"] = relaxed_positions(lay, X, quads, CLOSED_FACE_RELAX_SWEEPS)
        else:
            Y, info["relax"] = relaxed_positions(lay, X, quads, CLOSED_DEEP_PULL_SWEEPS,
                                                 guard=CLOSED_DEEP_PULL_GUARD, pull=pull)
    else:
        Y, info = map_face_onto_sheet(s.v, s.f, X, quads, density_sigma=density_sigma,
                                      metric_iterations=metric_iterations, X_ref=X_ref,
                                      gap_cap=CLOSED_GAP_CAP, rim_band=band,
                                      anchor_sigma=CLOSED_ANCHOR_SIGMA,
                                      loop_sigma=CLOSED_LOOP_SIGMA)
    if not np.isfinite(Y).all():  # a degenerate part (singular map): keep the sliding
        return None, dict(skipped="the disk map of the part is not finite")
    info.update(sheet_faces=int(len(s.f)), part_faces=int(len(top_surf.f)))
    return Y, info


def relaxed_positions(layout: dict, X: np.ndarray, quads: np.ndarray, n_sweeps: int,
                      omega: float | None = None, guard: float | None = None, pull=None):
    """Positions (n, 3) (rows of nodes not in ``quads`` from X) of the face ``quads`` whose
    disk layout ``layout`` (:func:`map_face_uv`) is relaxed by :func:`relax_face_in_disk`
    (``n_sweeps``; the face's rim held), and the relaxation's info."""
    from kneeprep.geometry import param2d as P2
    rim = P2.boundary_loop(quads, X)
    fixed = np.zeros(len(X), bool); fixed[rim] = True
    uv, info = relax_face_in_disk(layout, layout["uv_q"], quads, fixed, n_sweeps,
                                  CLOSED_FACE_RELAX_OMEGA if omega is None else omega,
                                  CLOSED_FACE_RELAX_GUARD if guard is None else guard, pull,
                                  CLOSED_FACE_RELAX_STEP)
    nodes = np.unique(quads)
    fi, bary, _ = P2.locate(layout["uv_t"], layout["f"], uv[nodes])
    out = X.copy()
    out[nodes] = np.einsum("pk,pkd->pd", bary, layout["v"][layout["f"][fi]])
    layout["uv_q"] = uv
    return out, info


def _part_sheet(cf, key: str):
    """(sheet, cut info) of the column fit's articular (``key`` "top") or deep ("bottom") part:
    None, None without CLOSED_PENINSULA_RADIUS (place_face_on_part cleans the part itself);
    else the part's clean sheet with its peninsulas cut off, which then also replaces the
    part and its rim line for the sliding after the fit (cf.top_surf / top_rim, bot_surf /
    bot_rim), so nodes at the cut are not drawn back into the peninsula."""
    if CLOSED_PENINSULA_RADIUS <= 0:
        return None, None
    s = articular_sheet(cf.top_surf if key == "top" else cf.bot_surf)
    if s is None:
        return None, None
    return cut_part_peninsulas(cf, key, s, CLOSED_PENINSULA_RADIUS, CLOSED_PENINSULA_MIN_AREA)


def cut_part_peninsulas(cf, key: str, s, radius: float, min_area: float):
    """(sheet, cut info) of :func:`cut_peninsulas` on the clean sheet ``s`` of the column fit's
    articular (``key`` "top") or deep ("bottom") part; when something was cut, the cut sheet
    and its rim line replace the part for the sliding after the fit (cf.top_surf / top_rim,
    bot_surf / bot_rim), so nodes at the cut are not drawn back into the peninsula."""
    from kneeprep.geometry.morph import Polyline
    s2, cut = cut_peninsulas(s, radius, min_area)
    if cut["pieces_cut"]:
        be = s2.boundary_edges()
        rim = Polyline(s2.v[be[:, 0]], s2.v[be[:, 1]])
        if key == "top":
            cf.top_surf, cf.top_rim = s2, rim
        else:
            cf.bot_surf, cf.bot_rim = s2, rim
    return s2, cut


def deep_pull_weights(quads: np.ndarray, X: np.ndarray, beta: float, rows) -> np.ndarray:
    """(n,) pull weights of the nodes of the face ``quads`` (q, 4) (rows of X (n, 3)): 0 up to
    ``rows[0]`` edges from the face's rim, ``beta`` from ``rows[1]`` edges on, linear between
    (``rows`` (0, 0): beta everywhere, the rim itself held anyway)."""
    from kneeprep.geometry import param2d as P2
    rim = P2.boundary_loop(quads, X)
    e = np.concatenate([quads[:, [k, (k + 1) % 4]] for k in range(4)])
    e = np.unique(np.sort(e, axis=1), axis=0)
    depth = P2.graph_depth(e, len(X), rim)
    r0, r1 = float(rows[0]), float(rows[1])
    if r1 <= r0:
        return np.where(depth > r0, beta, 0.0) if r0 > 0 else np.full(len(X), float(beta))
    return beta * np.clip((depth - r0) / (r1 - r0), 0.0, 1.0)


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
                                                    CLOSED_METRIC_ITERATIONS, X_ref,
                                                    anchor_sigma=CLOSED_ANCHOR_SIGMA,
                                      loop_sigma=CLOSED_LOOP_SIGMA)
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
        sheet, cut = _part_sheet(cf, "bottom")  # the deep hook cut too (and its rim line)
        deep = sheet if sheet is not None else (articular_sheet(cf.bot_surf) or cf.bot_surf)
        D, info = deep_in_top_disk(lay, deep, lay["uv_q"][T])
        if cut is not None:
            info["peninsulas"] = cut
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
    pull = None
    if CLOSED_DEEP_PULL > 0:  # deep nodes drawn to the deep points closest to their top nodes
        U = X.copy(); U[B] = (cf.bot_surf if sheet is None else sheet).closest(P)[0]
        pull = (U, deep_pull_weights(cf.topo.faces[bot], X, CLOSED_DEEP_PULL,
                                     (CLOSED_DEEP_PULL_FROM, CLOSED_DEEP_PULL_TO)))
    # rim spaced by the undeformed template's rim, or (CLOSED_DEEP_RIM_FROM_TOP) by the deep
    # points closest to the placed top rim nodes (Xd's rim)
    ref = cf.topo.X0 if M.SHEET_RIM_TEMPLATE_SPACING and not CLOSED_DEEP_RIM_FROM_TOP else None
    Y, info = place_face_on_part(Xd, cf.topo.faces[bot], cf.bot_surf, ref,
                                CLOSED_DENSITY_SIGMA, CLOSED_METRIC_ITERATIONS, sheet=sheet,
                                pull=pull)
    if cut is not None:
        info["peninsulas"] = cut
    cf.closed_relayout["deep"] = info
    return None if Y is None else Y[B]


def _tri_jacobians(uv_t: np.ndarray, v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """(m, 3, 2) derivative d(3D point) / d(disk position) of the affine map of each sheet
    triangle (``uv_t`` (nv, 2) disk positions of the vertices ``v`` (nv, 3), faces ``f``)."""
    a2 = uv_t[f]; a3 = v[f]
    E2 = np.stack([a2[:, 1] - a2[:, 0], a2[:, 2] - a2[:, 0]], -1)      # (m, 2, 2) columns
    E3 = np.stack([a3[:, 1] - a3[:, 0], a3[:, 2] - a3[:, 0]], -1)      # (m, 3, 2)
    det = E2[:, 0, 0] * E2[:, 1, 1] - E2[:, 0, 1] * E2[:, 1, 0]
    det = np.where(np.abs(det) > 1e-300, det, 1e-300)
    inv = np.stack([np.stack([E2[:, 1, 1], -E2[:, 0, 1]], -1),
                    np.stack([-E2[:, 1, 0], E2[:, 0, 0]], -1)], -2) / det[:, None, None]
    return np.einsum("mij,mjk->mik", E3, inv)


def quad_corner_sj(P: np.ndarray, quads: np.ndarray, normal=None) -> np.ndarray:
    """(q, 4) scaled Jacobian of the corners of the quads ``quads`` (q, 4) of points P (n, 3)
    (or (n, 2), then in the plane z = 0): sin of the corner angle, signed by the quad's normal
    (``normal`` (3,) or (q, 3); default the cross product of its diagonals), so a convex quad
    has all four in (0, 1] and a square 1; with a given normal a quad turned over has all four
    negative."""
    Q = P[quads]
    if Q.shape[-1] == 2:
        Q = np.concatenate([Q, np.zeros(Q.shape[:-1] + (1,))], -1)
    if normal is None:
        nrm = np.cross(Q[:, 2] - Q[:, 0], Q[:, 3] - Q[:, 1])
    else:
        nrm = np.broadcast_to(np.asarray(normal, float), (len(Q), 3))
    nrm = nrm / np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-300)
    e1 = np.roll(Q, -1, axis=1) - Q          # corner k: edge to k + 1
    e2 = np.roll(Q, 1, axis=1) - Q           # and to k - 1
    c = np.einsum("qkd,qd->qk", np.cross(e1, e2), nrm)
    return c / np.maximum(np.linalg.norm(e1, axis=2) * np.linalg.norm(e2, axis=2), 1e-300)


def relax_face_in_disk(layout: dict, uv_q: np.ndarray, quads: np.ndarray, fixed: np.ndarray,
                       n_sweeps: int, omega: float = 0.5, guard: float = 0.5, pull=None,
                       max_step: float = 0.0):
    """``n_sweeps`` sweeps of a Laplacian relaxation of the face ``quads`` (q, 4) measured on the
    sheet in 3D, the nodes moving in the sheet's disk map (``layout`` of :func:`map_face_uv`):
    each free node (not ``fixed`` (n,) bool) is pulled ``omega`` of the way to the mean 3D
    position of its edge neighbours, the move brought back into the disk by the least-squares
    inverse of the sheet map's derivative at the node (so the node stays on the sheet).  A
    move is undone (repeatedly, as in morph.smooth) when a quad of the node flips in the
    disk, leaves the sheet's disk, or its worst 3D corner (:func:`quad_corner_sj`) drops below
    min(before, ``guard``).  ``pull`` = (points (n, 3), beta (scalar or (n,))): the goal is
    (1 - beta) x the neighbours' mean + beta x the node's point (e.g. the deep face's nodes
    drawn under their top nodes).  ``max_step`` > 0: every node's 3D move per sweep limited
    to that many mm.  Returns (uv (n, 2), info)."""
    from kneeprep.geometry import param2d as P2
    v, f, uv_t = layout["v"], layout["f"], layout["uv_t"]
    J = _tri_jacobians(uv_t, v, f)
    nodes = np.unique(quads)
    n = len(uv_q)
    e = np.concatenate([quads[:, [k, (k + 1) % 4]] for k in range(4)])
    e = np.unique(np.sort(e, axis=1), axis=0)
    deg = np.bincount(e.ravel(), minlength=n).astype(float)
    free = np.zeros(n, bool); free[nodes] = True; free &= ~np.asarray(fixed, bool)
    uv = uv_q.copy()

    def place(u):
        fi, bary, score = P2.locate(uv_t, f, u[nodes])
        Y = np.zeros((n, 3)); Y[nodes] = np.einsum("pk,pkd->pd", bary, v[f[fi]])
        F = np.zeros(n, np.int64); F[nodes] = fi
        S = np.zeros(n); S[nodes] = score
        return Y, F, S

    Y, F, S = place(uv)
    sj3 = quad_corner_sj(Y, quads).min(1)
    # orientation of each quad in the disk (+z or -z), kept by every accepted move
    q0 = quad_corner_sj(uv, quads, normal=(0.0, 0.0, 1.0))
    nz = np.where(q0.sum(1) >= 0, 1.0, -1.0)[:, None] * np.array([0.0, 0.0, 1.0])
    q2 = quad_corner_sj(uv, quads, normal=nz).min(1)
    n_moved = 0
    for _ in range(int(n_sweeps)):
        avg = np.zeros((n, 3))
        np.add.at(avg, e[:, 0], Y[e[:, 1]]); np.add.at(avg, e[:, 1], Y[e[:, 0]])
        avg /= np.maximum(deg, 1)[:, None]
        if pull is not None:
            b = np.broadcast_to(np.asarray(pull[1], float), (n,))[:, None]
            avg = (1.0 - b) * avg + b * pull[0]
        d3 = omega * (avg - Y)
        if max_step > 0:  # small steps: a large uniform shift next to held nodes would flip
            ln = np.linalg.norm(d3, axis=1, keepdims=True)
            d3 *= np.minimum(1.0, max_step / np.maximum(ln, 1e-300))
        Ji = J[F]                                              # (n, 3, 2)
        JtJ = np.einsum("nik,nil->nkl", Ji, Ji)
        rhs = np.einsum("nik,ni->nk", Ji, d3)
        det = JtJ[:, 0, 0] * JtJ[:, 1, 1] - JtJ[:, 0, 1] * JtJ[:, 1, 0]
        ok = free & (np.abs(det) > 1e-300)
        duv = np.zeros((n, 2))
        dd = np.where(ok, det, 1.0)
        duv[:, 0] = (JtJ[:, 1, 1] * rhs[:, 0] - JtJ[:, 0, 1] * rhs[:, 1]) / dd
        duv[:, 1] = (JtJ[:, 0, 0] * rhs[:, 1] - JtJ[:, 1, 0] * rhs[:, 0]) / dd
        duv[~ok] = 0
        un = uv + duv
        moved = ok.copy()
        while True:
            Yn, Fn, Sn = place(un)
            q2n = quad_corner_sj(un, quads, normal=nz).min(1)
            flip = (q2n <= 0) & (q2n < q2)
            sjn = quad_corner_sj(Yn, quads).min(1)
            bad = flip | ((sjn < np.minimum(sj3, guard)) & (sjn < sj3 - 1e-9))
            out = moved & (Sn < -1e-9)
            bn = np.unique(quads[bad]) if bad.any() else np.zeros(0, np.int64)
            bn = bn[moved[bn]]
            undo = np.zeros(n, bool); undo[bn] = True; undo |= out
            if not undo.any():
                break
            un[undo] = uv[undo]; moved &= ~undo
        if not moved.any():
            break
        n_moved += int(moved.sum())
        uv, Y, F, sj3, q2 = un, Yn, Fn, sjn, q2n
    return uv, dict(sweeps=int(n_sweeps), node_moves=n_moved)

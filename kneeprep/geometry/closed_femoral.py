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
#: Rim spacing-ratio smoothing [rim segments] and metric re-solves of both faces' disk maps
#: (param2d.rim_correspondence / metric_relax), as the open sheet's morph.SHEET_RIM_DENSITY_SIGMA
#: and SHEET_METRIC_ITERATIONS.
CLOSED_DENSITY_SIGMA = 4.0
CLOSED_METRIC_ITERATIONS = 3
#: Aspect-ratio scale a of the local optimisation's score min(SJ, a / AR, 1.5 h / longest edge)
#: for the femoral sheet on a closed target (the open sheet uses morph.SHEET_OPT_AR_SCALE, 10):
#: with both faces mapped, a = 5 / 10 / 20: pyMSKT min SJ 0.179 / 0.007 / 0.007, AR 27 / 40 /
#: 64; sample 0.110 / 0.109 / 0.106, AR 42 / 92 / 123.
CLOSED_OPT_AR_SCALE = 5.0


def articular_sheet(top_surf):
    """The largest clean piece (edge-connected, no bow-tie vertex) of a closed target's
    articular part ``top_surf`` (a :class:`kneeprep.geometry.morph.Surface`); None when it has
    fewer than half the part's faces or no boundary (then the caller keeps the sliding)."""
    from kneeprep.geometry.morph import _clean_sheet
    s = _clean_sheet(top_surf)
    if len(s.f) < 0.5 * len(top_surf.f) or len(s.boundary_edges()) < 3:
        return None
    return s


def place_face_on_part(X: np.ndarray, quads: np.ndarray, top_surf, X_ref: np.ndarray | None,
                      density_sigma: float, metric_iterations: int):
    """Positions (n, 3) of the nodes of the face ``quads`` (q, 4) into X (n, 3) [mm] laid out
    on a part ``top_surf`` (articular or deep) of a closed target by the disk map
    (:func:`kneeprep.geometry.param2d.map_face_onto_sheet`, rim correspondence spaced by
    ``X_ref``'s rim, its spacing ratio smoothed over ``density_sigma`` rim segments,
    ``metric_iterations`` metric re-solves).  Returns (positions (n, 3), info dict) or
    (None, info) when the part gives no usable sheet."""
    from kneeprep.geometry.param2d import map_face_onto_sheet
    s = articular_sheet(top_surf)
    if s is None:
        return None, dict(skipped="the articular part has no clean sheet piece")
    Y, info = map_face_onto_sheet(s.v, s.f, X, quads, density_sigma=density_sigma,
                                  metric_iterations=metric_iterations, X_ref=X_ref)
    if not np.isfinite(Y).all():  # a degenerate part (singular map): keep the sliding
        return None, dict(skipped="the disk map of the part is not finite")
    info.update(sheet_faces=int(len(s.f)), part_faces=int(len(top_surf.f)))
    return Y, info


def fit_top_closed(cf, X: np.ndarray):
    """Hook of :meth:`kneeprep.geometry.morph._ColumnFit.fit` for the femoral sheet template on
    a closed target: the top-face node positions (k, 3) in the order of ``cf.cols[:, -1]``, or
    None (keep the sliding) when the articular part gives no sheet.  Records the map's info in
    ``cf.closed_relayout``."""
    from kneeprep.geometry import morph as M
    top = M.TOP_BOTTOM[cf.t.kind][0]
    T = cf.cols[:, -1]
    Y, info = place_face_on_part(X, cf.topo.faces[top], cf.top_surf,
                                cf.topo.X0 if M.SHEET_RIM_TEMPLATE_SPACING else None,
                                CLOSED_DENSITY_SIGMA, CLOSED_METRIC_ITERATIONS)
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
    if not CLOSED_DEEP_MAP:
        return None
    from kneeprep.geometry import morph as M
    bot = M.TOP_BOTTOM[cf.t.kind][1]
    T = cf.cols[:, -1]; B = cf.cols[:, 0]
    Xd = X.copy(); Xd[T] = P
    Xd[B] = cf.bot_surf.closest(P)[0]
    Y, info = place_face_on_part(Xd, cf.topo.faces[bot], cf.bot_surf,
                                cf.topo.X0 if M.SHEET_RIM_TEMPLATE_SPACING else None,
                                CLOSED_DENSITY_SIGMA, CLOSED_METRIC_ITERATIONS)
    cf.closed_relayout["deep"] = info
    return None if Y is None else Y[B]

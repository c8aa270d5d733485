"""The patellar cartilage template on a CLOSED target (a label map's cartilage surface).

Where the default column fit loses quality on the closed patellar targets of the test data
(pyMSKT, the sample specimen; measured in docs/meshing.md, section "Session 7: closed patellar
cartilage"): most elements with scaled Jacobian < 0.3 or aspect ratio > 10 lie within 2 mm of
the target's tunnels (the faces slide along the tunnels' edges), the rest at the rim.  This
path, switched by ``MeshParams.closed_patellar_relayout``, changes four things for that
template only (a plate template whose name starts with ``patellar``, on a closed target):

1. the tunnels and the bays of the footprint narrower than ``closed_patellar_bay_width`` are
   plugged (:func:`kneeprep.geometry.repair.repair_plate_target`, as ``close_tunnels`` with
   ``tunnel_bay_width``); distances and volume are then measured against the plugged target;
2. the rim sliver thinner than ``closed_patellar_rim_thickness`` goes to the side (instead of
   ``rim_thickness``);
3. the articular and the deep face are laid out on the target's articular / deep part, each
   cut out as a sheet (:func:`kneeprep.geometry.closed_femoral.articular_sheet`), by the disk
   map (:func:`kneeprep.geometry.param2d.map_face_onto_sheet`; :func:`fit_top` /
   :func:`fit_bottom`, with this module's own settings: until session 8 the path called the
   closed femoral hooks and so inherited their peninsula cut, tuned for the femoral sheet):
   a one-to-one placement with the rim on the part's boundary, instead of closest-point
   sliding;
4. the inner nodes of the rim columns slide on the target's side part (as the menisci's side
   nodes do) instead of staying on the straight line between the column's ends, so the side
   wall can follow a rounded edge.

The hooks are in :func:`kneeprep.geometry.morph.morph_template` (:func:`applies`,
:func:`effective_params`, :func:`setup_fit`) and in ``_ColumnFit.fit`` (``cf.fit_top_hook`` /
``cf.fit_bottom_hook``, set by :func:`setup_fit`).
"""
from __future__ import annotations

import numpy as np


def applies(template, open_sheet: bool, params) -> bool:
    """True when the closed patellar path is used: ``params.closed_patellar_relayout`` on, a
    plate template whose name starts with ``patellar``, and a closed target."""
    return bool(params.closed_patellar_relayout and template.kind == "plate"
                and not open_sheet and str(template.name).startswith("patellar"))


def effective_params(params):
    """The MeshParams the morph uses on this path: ``close_tunnels`` on, ``tunnel_bay_width``
    = ``closed_patellar_bay_width``, ``rim_thickness`` = ``closed_patellar_rim_thickness``;
    every other field (the targets among them) unchanged."""
    return params.model_copy(update=dict(close_tunnels=True,
                                         tunnel_bay_width=params.closed_patellar_bay_width,
                                         rim_thickness=params.closed_patellar_rim_thickness))


#: Settings of the two disk maps on this path (their own: the closed femoral path's constants
#: in closed_femoral.py are tuned for the femoral sheet).  Peninsulas of the articular / deep
#: parts narrower than 2 x PENINSULA_RADIUS [mm] (area >= PENINSULA_MIN_AREA mm^2) are cut off
#: before the maps (closed_femoral.cut_peninsulas; 0 = off).  Off here: with the femoral 2.5 mm
#: (what this path inherited from closed_femoral.CLOSED_PENINSULA_RADIUS after session 7) the
#: patellar rim's spurs are cut: sample 0.025 / 0.285 / 69.5 / 1.10 mm / -7.66 % (5 unmet),
#: pyMSKT 0.019 / 0.264 / 18.7 / 0.71 mm / -3.40 % (5), against 0.109 / 0.374 / 12.7 / 0.49 mm
#: / -1.95 % (3) and 0.206 / 0.254 / 19.3 / 0.77 mm / -0.50 % (4) without the cut
#: (docs/meshing.md, session 8, S8-H3).
PENINSULA_RADIUS = 0.0
PENINSULA_MIN_AREA = 8.0
#: Rim spacing-ratio smoothing [rim segments] and metric re-solves of both maps
#: (param2d.rim_correspondence density_sigma, param2d.metric_relax), as the femoral path.
DENSITY_SIGMA = 4.0
METRIC_ITERATIONS = 3
#: Every gap between consecutive rim nodes on the part's boundary loop limited to this many
#: mean gaps (param2d.cap_gaps; 0 = off).  Off: 1.3 / 1.6 give sample 0.078 / 0.340 / 12.4 /
#: 0.59 mm / -2.55 % (5 unmet) and 0.112 / 0.374 / 12.7 / 0.46 mm / -1.94 % (3), pyMSKT
#: 0.089 / 0.145 / 35.0 / 0.70 mm (4) and 0.124 / 0.173 / 36.9 / 0.60 mm (4): the lateral
#: lobe's long edges (4.6-5.0 mm) are the outer ring row's radial edges, not rim gaps.
RIM_GAP_CAP = 0.0
#: After the deep map, each deep node moved toward the deep part's closest point to its
#: articular node by the weight clip((d - DEEP_UNDER_FROM) / DEEP_UNDER_RAMP, 0, 1), d = its
#: face-graph distance [edges] from the rim (:func:`under_weights`, :func:`stand_under`; ramp
#: 0 = off): the rim rows keep the map's layout, the interior columns stand under their
#: articular nodes.  The two disk maps lay the faces out differently inside (pyMSKT: deep
#: nodes a median 2.0 mm, p90 3.9 mm from the deep point under their articular node, the mean
#: offset 2.0 mm in one direction, i.e. a shift, columns leaning 57 deg; sample 1.1 / 2.2 mm),
#: so 877 / 459 of the 1152 elements leave the fit below SJ 0.5.  Off: from 2, ramp 4 takes
#: pyMSKT from 4 to 3 unmet (0.227 / 0.324 / 15.5 / 0.42 mm / -1.0 %) but the sample from 3 to
#: 5 (-2.5 %, max 0.54 mm); docs/meshing.md, session 8 (S8-H3), with the other ramps.
DEEP_UNDER_RAMP = 0.0
DEEP_UNDER_FROM = 2.0
#: True: the rim columns' inner nodes slide on the target's side part (S7-H4); False: they stay
#: on the straight line between the column's ends, as on the sliding path.
SIDE_NODES_ON_WALL = True
#: Distance gate of the fine-tuning searches after the face fit on this path (the quality
#: search, the worst-sample refinement and the final pass's polish; a factor of
#: max_max_distance, as face_fit_max.MAX_FIT_UPTO_MENISCUS for the menisci; 0 = the generic
#: face_fit_max.MAX_FIT_UPTO, 2).  With the generic gate, one spot 1.33 mm off the target
#: (pyMSKT, seed 0 of 1e-3 mm noise) skipped both searches and the mesh kept it; with 3 the
#: searches run: max 1.33 -> 0.88 mm, volume -1.89 -> -0.02 %, min SJ 0.087 -> 0.105, p1 0.113
#: -> 0.134 (unmet targets 4 -> 4).  The 11 other patellar rows (exact and seeds 0-4 of
#: pyMSKT and the sample) print the same figures (docs/meshing.md, S12-G).
FIT_UPTO = 3.0
#: The target's faces are labelled articular where the cosine between their normal and the
#: patella's normal exceeds this (morph.label_target_parts; the other plates: 0.5).  And the
#: boundary is offset along its normals to the target's volume at the end, at most
#: VOLUME_OFFSET_CAP mm either way (kneeprep.geometry.volume_offset; 0 = off).  At 0.5 the
#: label map's rounded lateral edge is labelled side in patches inside the articular face and
#: in a broad band; the sample's mesh held 1.7-2.5 % less than the plugged target (the whole
#: deficit within 3 mm of the rim), at the 2 % target.  Unmet targets over the 12 rows
#: (pyMSKT / sample, exact and seeds 0-4 of 1e-3 mm noise; docs/meshing.md, S12-V): 0.5 and
#: no offset 23 / 21; 0.5 with the offset 23 / 19; 0.45 with it 23 / 11; 0.4 with it 22 / 10,
#: no row worse than 0.5 with the offset (0.4 without it: 22 / 14, one row worse).
ARTICULAR_COS = 0.4
VOLUME_OFFSET_CAP = 0.05
#: The finishes tried on this path, in order (S13-A): True = with the aspect-ratio search the
#: menisci have (face_fit_max.refine_aspect_of: the nodes of the elements above
#: MENISCUS_AR_FROM x max_aspect_ratio moved one at a time, a move kept only if it lowers the
#: largest aspect ratio of the node's elements, drops none of them below min(its scaled
#: Jacobian, 0.5) and keeps the node's faces within quality_fit_distance of the target), False
#: = without it; each then the worst-sample refinement, the final optimisation pass and the
#: volume offset (:func:`best_finish`: the next is tried only while targets are unmet, and kept
#: only with fewer unmet; () = the one finish without the search, as before session 13).
#: The rows are in docs/meshing.md, S13-A.
FINISH_AR_FIT = (True, False)


def best_finish(finish, X, variants, unmet_of):
    """The finish of the fewest unmet targets: ``finish(X, v)`` -> (X, info) for each v of
    ``variants`` in order, stopping at the first that meets every target; a later one replaces
    the kept one only when it leaves fewer targets unmet (``unmet_of(X)`` -> set of names;
    ties keep the earlier).  Returns (X, info of the kept finish, report entry: ``variants``
    [{ar_fit, unmet}] of the finishes run and ``kept``, the index of the kept one)."""
    best = None; runs = []
    for i, v in enumerate(variants):
        Y, info = finish(X, v)
        unmet = unmet_of(Y)
        runs.append(dict(ar_fit=bool(v), unmet=sorted(unmet)))
        if best is None or len(unmet) < len(best[2]):
            best = (Y, info, unmet, i)
        if not best[2]:
            break
    return best[0], best[1], dict(variants=runs, kept=best[3])


def under_weights(depth: np.ndarray, start: float, ramp: float) -> np.ndarray:
    """(k,) weights clip((depth - start) / ramp, 0, 1) of nodes at graph distances ``depth``
    (k,) from the rim (0 on the rim and up to ``start`` edges in, 1 from ``start + ramp``
    edges in); all 0 when ``ramp`` <= 0."""
    depth = np.asarray(depth, float)
    if ramp <= 0:
        return np.zeros(len(depth))
    return np.clip((depth - start) / ramp, 0.0, 1.0)


def stand_under(D: np.ndarray, Q: np.ndarray, w: np.ndarray, project) -> np.ndarray:
    """Deep nodes D (k, 3) moved the fraction ``w`` (k,) of the way to Q (k, 3) (the deep
    points under their articular nodes) and put back on the deep part by ``project``
    (closest-point function returning (points, ...))."""
    return project(D + np.asarray(w, float)[:, None] * (Q - D))[0]


def _sheet(cf, key: str):
    """(sheet, info) of the column fit's articular (``key`` "top") or deep ("bottom") part: its
    largest clean piece (closed_femoral.articular_sheet), peninsulas cut with PENINSULA_RADIUS
    (the part and its rim line for the sliding after the fit then replaced by the cut sheet);
    (None, info) when the part gives no sheet."""
    from kneeprep.geometry.closed_femoral import articular_sheet, cut_part_peninsulas
    part = cf.top_surf if key == "top" else cf.bot_surf
    s = articular_sheet(part)
    if s is None:
        return None, dict(skipped="the part has no clean sheet piece")
    info = dict(sheet_faces=int(len(s.f)), part_faces=int(len(part.f)))
    if PENINSULA_RADIUS > 0:
        s, info["peninsulas"] = cut_part_peninsulas(cf, key, s, PENINSULA_RADIUS,
                                                    PENINSULA_MIN_AREA)
    return s, info


def _map(s, X, quads, X_ref):
    """Positions (n, 3) of the face ``quads``'s nodes laid out on the sheet ``s`` by the disk
    map (param2d.map_face_onto_sheet with this module's settings), or None when not finite."""
    from kneeprep.geometry.param2d import map_face_onto_sheet
    Y, info = map_face_onto_sheet(s.v, s.f, X, quads, density_sigma=DENSITY_SIGMA,
                                  metric_iterations=METRIC_ITERATIONS, X_ref=X_ref,
                                  gap_cap=RIM_GAP_CAP)
    if not np.isfinite(Y).all():
        return None, dict(info, skipped="the disk map of the part is not finite")
    return Y, info


def fit_top(cf, X: np.ndarray):
    """Hook ``cf.fit_top_hook`` of :meth:`kneeprep.geometry.morph._ColumnFit.fit`: the
    articular nodes (k, 3) in the order of ``cf.cols[:, -1]`` laid out on the target's
    articular part, rim spaced by the undeformed template's rim; None = keep the sliding."""
    from kneeprep.geometry import morph as M
    top = M.TOP_BOTTOM[cf.t.kind][0]
    s, info = _sheet(cf, "top")
    Y = None
    if s is not None:
        Y, minfo = _map(s, X, cf.topo.faces[top], cf.topo.X0)
        info.update(minfo)
    cf.closed_relayout.update(info)
    cf.map_info = cf.closed_relayout  # reported as the morph's sheet_map
    return None if Y is None else Y[cf.cols[:, -1]]


def fit_bottom(cf, X: np.ndarray, P: np.ndarray):
    """Hook ``cf.fit_bottom_hook``: the deep nodes (k, 3) in the order of ``cf.cols[:, 0]`` laid
    out on the target's deep part, each started at the deep point closest to its articular node
    in P (k, 3); None = keep the sliding."""
    from kneeprep.geometry import morph as M
    T = cf.cols[:, -1]; B = cf.cols[:, 0]
    bot = M.TOP_BOTTOM[cf.t.kind][1]
    Xd = X.copy(); Xd[T] = P
    Xd[B] = cf.bot_surf.closest(P)[0]
    s, info = _sheet(cf, "bottom")
    Y = None
    if s is not None:
        Y, minfo = _map(s, Xd, cf.topo.faces[bot], cf.topo.X0)
        info.update(minfo)
    if Y is not None and DEEP_UNDER_RAMP > 0:
        from kneeprep.geometry.param2d import graph_depth
        q = cf.topo.faces[bot]
        e = np.unique(np.sort(np.concatenate([q[:, [k, (k + 1) % 4]] for k in range(4)]), 1),
                      axis=0)
        w = under_weights(graph_depth(e, len(X), B[cf.rim_col])[B], DEEP_UNDER_FROM,
                          DEEP_UNDER_RAMP)
        D = stand_under(Y[B], cf.bot_surf.closest(P)[0], w, cf.bot_surf.closest)
        D[cf.rim_col] = Y[B[cf.rim_col]]
        cf.closed_relayout["deep"] = dict(info, under_ramp=float(DEEP_UNDER_RAMP),
                                          under_from=float(DEEP_UNDER_FROM))
        return D
    cf.closed_relayout["deep"] = info
    return None if Y is None else Y[B]


def setup_fit(cf) -> dict:
    """Set a :class:`kneeprep.geometry.morph._ColumnFit` for this path: both faces by the disk
    map (``cf.closed_relayout`` with this module's :func:`fit_top` / :func:`fit_bottom` as
    ``cf.fit_top_hook`` / ``cf.fit_bottom_hook``, read by ``_ColumnFit.fit``) and the rim
    columns' inner nodes on the side part (``cf.project_side``; only when the target has a
    side part).  Returns the report entry (dict)."""
    cf.closed_relayout = {}
    cf.fit_top_hook = fit_top
    cf.fit_bottom_hook = fit_bottom
    side = SIDE_NODES_ON_WALL and cf.side_surf is not None and cf.cols.shape[1] > 2
    cf.project_side = side
    return dict(faces_mapped=True, rim_columns_on_side=bool(side))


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
   cut out as a sheet, by the disk map of the closed femoral path
   (:func:`kneeprep.geometry.closed_femoral.fit_top_closed` / ``fit_bottom_closed``, called,
   not changed): a one-to-one placement with the rim on the part's boundary, instead of
   closest-point sliding;
4. the inner nodes of the rim columns slide on the target's side part (as the menisci's side
   nodes do) instead of staying on the straight line between the column's ends, so the side
   wall can follow a rounded edge.

The hooks are in :func:`kneeprep.geometry.morph.morph_template` (:func:`applies`,
:func:`effective_params`, :func:`setup_fit`).
"""
from __future__ import annotations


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


def setup_fit(cf) -> dict:
    """Set a :class:`kneeprep.geometry.morph._ColumnFit` for this path: both faces by the disk
    map (``cf.closed_relayout``, read by ``_ColumnFit.fit``) and the rim columns' inner nodes on
    the side part (``cf.project_side``; only when the target has a side part).  Returns the
    report entry (dict)."""
    cf.closed_relayout = {}
    side = cf.side_surf is not None and cf.cols.shape[1] > 2
    cf.project_side = side
    return dict(faces_mapped=True, rim_columns_on_side=bool(side))

"""In-plane re-layout of a CLOSED plate target's articular and deep faces (option, measured).

The open-plate relaxation (:mod:`kneeprep.geometry.plate_relax`, S5-H1) lays a plate's top
face out again on an open articular sheet: rim nodes by arc length on the sheet's clean rim
curve, interior nodes by a mean-value harmonic map in the sheet's mean plane, lifted onto the
sheet.  A closed plate target (a label map's tibial or patellar cartilage) has no sheet, but
the morph's face labels cut one out of it: the articular part (its small holes capped by fans,
``part_holes``) is an open sheet whose boundary is the articular rim line, and so is the deep
part.  :func:`setup_closed_plate` prepares the same relaxation on those cut-out parts
(``faces``: the articular face, the deep face, or both); :func:`place_closed_deep` lays the
deep face out.  Where a part is not a height field over its mean plane (a rim curling over
more than ``fold_tilt``) or has no usable rim curve the column fit keeps its sliding and the
report (``closed_plate_relax``) says why.

Lengths mm.
"""
from __future__ import annotations

import numpy as np


def setup_closed_plate(cf, tq: np.ndarray, pos: np.ndarray, opts: dict,
                       faces: str = "both") -> dict:
    """Prepare the re-layout of a closed plate's faces for a ``morph._ColumnFit`` ``cf``.

    Parameters
    ----------
    cf : kneeprep.geometry.morph._ColumnFit
        Column fit of a plate template on a closed target, after its parts (``top_surf``,
        ``bot_surf``: the articular / deep parts with their small holes capped) are set.
    tq : (q, 4) int
        Top-face quads (template node indices).
    pos : (n_nodes,) int
        Column index of each top node (-1 elsewhere).
    opts : dict
        ``neck``, ``sigma`` (rim curve), ``n_even``, ``rim_cell``, ``n_metric`` as for
        :func:`kneeprep.geometry.plate_relax.setup_open_plate`.
    faces : {"articular", "deep", "both"}

    Returns
    -------
    dict
        Report entry: per face ``skipped`` (why the sliding is kept) or the rim loop's info.
        ``cf.relax`` (top face, used by ``place_open_plate``) and ``cf.relax_bottom`` (deep
        face, used by :func:`place_closed_deep`) are set on success.
    """
    from kneeprep.geometry.plate_relax import setup_open_plate
    if faces not in ("articular", "deep", "both"):
        raise ValueError(f"closed_plate_relax: faces must be 'articular', 'deep' or 'both', "
                         f"got {faces!r}")
    info = {}
    cf.closed_relax_info = info
    opts = dict(opts, trim_factor=0.0)  # the rim sliver is cut by the closed fit already
    for key in (("top", "bottom") if faces == "both" else
                ("top",) if faces == "articular" else ("bottom",)):
        surf = cf.top_surf if key == "top" else cf.bot_surf
        rim_old = cf.top_rim if key == "top" else cf.bot_rim
        if surf is None or len(surf.f) < 20 or len(surf.boundary_edges()) < 3:
            info[key] = dict(skipped="no open part cut out of the target")
            continue
        old_relax, old_info = getattr(cf, "relax", None), getattr(cf, "relax_info", None)
        cf.relax = None
        top_surf, top_rim = cf.top_surf, cf.top_rim
        setup_open_plate(cf, surf, surf, tq, pos, opts)
        r = getattr(cf, "relax", None)
        cf.relax_info.pop("options", None)
        info[key] = cf.relax_info  # place_open_plate adds the top face's placement figures
        if key == "bottom":  # setup_open_plate writes the top's fields: move them
            if r is not None:
                cf.relax_bottom = r
                cf.bot_rim, cf.bot_surf = cf.top_rim, cf.top_surf
                r["rim_old"], r["surf_old"] = rim_old, surf
            cf.top_surf, cf.top_rim = top_surf, top_rim
            cf.relax, cf.relax_info = old_relax, old_info
    return info


def place_closed_deep(cf, B0: np.ndarray) -> np.ndarray | None:
    """Deep-face positions (n_columns, 3) laid out on the cut-out deep part, or None (then the
    caller slides as before; the old deep rim and part are restored).

    Parameters
    ----------
    cf : kneeprep.geometry.morph._ColumnFit
        With ``relax_bottom`` from :func:`setup_closed_plate`.
    B0 : (n_columns, 3) float
        Start positions of the deep nodes (closest deep points of the top nodes), mm.
    """
    from kneeprep.geometry.plate_relax import relax_face_on_sheet
    r = getattr(cf, "relax_bottom", None)
    if r is None:
        return None
    B = cf.cols[:, 0]
    P, inf = relax_face_on_sheet(B0, r["order"], cf.topo.X0[B], r["edges"], r["quads"],
                                 r["region"], r["loop"], r["n_even"], r["max_tilt"],
                                 rim_cell=r["rim_cell"], n_metric=r["n_metric"],
                                 fold_tilt=r["fold_tilt"])
    cf.closed_relax_info.setdefault("bottom", {}).update(
        {k: v for k, v in inf.items() if k != "placement"})
    if P is None:
        cf.bot_rim, cf.bot_surf = r["rim_old"], r["surf_old"]
        cf.relax_bottom = None
        return None
    return P

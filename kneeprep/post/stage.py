"""Stage entry points: post (per case) and report (per build)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from kneeprep.errors import KneeprepError
from kneeprep.io_util import file_hash, write_json_atomic
from kneeprep.post.frames import check_side
from kneeprep.post.kinematics import TF_COLUMNS
from kneeprep.post.tables import forces_table, kinematics_table, write_csv


def _load_model(kdeck):
    from kneeprep.model.model import Model
    if isinstance(kdeck, Model):
        return kdeck, None
    from kneeprep.formats.native import read_kdeck
    return read_kdeck(kdeck), Path(kdeck)


def _load_results(results):
    from kneeprep.model.results import Results
    if isinstance(results, Results):
        return results, None
    p = Path(results)
    if not p.is_file():
        raise KneeprepError(f"{p}: solver results not found (run the solve stage first)")
    try:
        from kneeprep.solver.results_io import read_results
    except ImportError as e:  # the solver package is written in parallel
        raise KneeprepError(f"{p}: cannot read results: kneeprep.solver.results_io unavailable ({e})") from None
    return read_results(p), p


def plateau_outline(model, tibia: str = "tibia") -> dict[str, list[list[float]]]:
    """Outline(s) of the tibial plateau in the tibial anatomical frame (lateral, anterior), mm.

    Uses the tibia body's surfaces whose name contains "cartilage" (one
    convex hull each: medial and lateral compartments), else hex bodies named
    "*tibial_cartilage*" (their nodes), else the top 10 mm of the "bone"
    surface (one hull).  Lateral is mirrored for a left knee by the caller's
    ``side`` (see :func:`run_post`); here x = anatomical z.  Empty if nothing
    usable.
    """
    from scipy.spatial import ConvexHull

    try:
        body = model.body(tibia)
    except KeyError:
        return {}
    A = np.asarray(body.anatomical_frame, float)
    clouds = {n: s.vertices for n, s in body.surfaces.items() if "cartilage" in n.lower()}
    if not clouds:
        clouds = {h.name: h.nodes for h in model.hex_bodies if "tibial_cartilage" in h.name.lower()}
    if not clouds and "bone" in body.surfaces:
        v = body.surfaces["bone"].vertices
        y = (v - A[:3, 3]) @ A[:3, 1]
        clouds = {"plateau": v[y > y.max() - 10.0]}
    out = {}
    for name, v in clouds.items():
        loc = (np.asarray(v, float) - A[:3, 3]) @ A[:3, :3]
        pts = loc[:, [2, 0]]
        if len(pts) < 3:
            continue
        try:
            hull = ConvexHull(pts)
        except Exception:  # noqa: BLE001 - degenerate (collinear) points: no outline
            continue
        out[name] = pts[hull.vertices].round(3).tolist()
    return out


def run_post(kdeck_path, results_path, out_dir, side: str, params=None) -> dict:
    """Post-process one solved case.

    Parameters
    ----------
    kdeck_path : the case's native deck (.kdeck), or a Model
    results_path : the solver's results.h5, or a Results
    out_dir : the case directory (OUT/<condition>/<case>/)
    side : "right" or "left"
    params : kneeprep.post.params.PostParams (defaults if None)

    Returns
    -------
    dict summary (also written to out_dir/post_summary.json): frames,
    complete, translation, columns, ranges {column: [min, max]}, peaks,
    plateau_outline, inputs (sha256), outputs.  Writes kinematics.csv and
    forces.csv (atomic).
    """
    from kneeprep.post.params import PostParams

    params = params or PostParams()
    side = check_side(side)
    model, mp = _load_model(kdeck_path)
    res, rp = _load_results(results_path)
    if len(res.time) == 0:
        raise KneeprepError(f"{rp or 'results'}: no output frames")
    names = {"femur": params.femur_body, "tibia": params.tibia_body, "patella": params.patella_body}
    kin = kinematics_table(model, res, side, params.translation, names)
    frc = forces_table(model, res, side, names)
    out = Path(out_dir)
    mm = model.meta or {}
    meta = {"kneeprep": "kinematics table", "side": side, "translation": params.translation,
            "model": model.name, "condition": mm.get("condition", ""), "case": mm.get("case", ""),
            "case_kind": mm.get("case_kind", ""), "complete": str(bool(res.complete))}
    kp = write_csv(out / "kinematics.csv", kin, meta)
    fp = write_csv(out / "forces.csv", frc, {**meta, "kneeprep": "forces table"})
    outline = plateau_outline(model, params.tibia_body)
    if side == "left":
        outline = {k: [[-x, y] for x, y in v] for k, v in outline.items()}

    def rng(a):
        a = np.asarray(a, float)
        a = a[np.isfinite(a)]
        return [float(a.min()), float(a.max())] if len(a) else [None, None]

    summary = {"side": side, "translation": params.translation, "condition": mm.get("condition"),
               "case": mm.get("case"), "case_kind": mm.get("case_kind"), "frames": int(len(res.time)),
               "complete": bool(res.complete), "message": res.message,
               "columns": {"kinematics": list(kin), "forces": list(frc)},
               "ranges": {c: rng(kin[c]) for c in TF_COLUMNS if c in kin} | {c: rng(v) for c, v in kin.items()
                                                                             if c.startswith("pf_")},
               "peaks": {c: rng(v)[1] for c, v in {**kin, **frc}.items() if c.endswith("_N")},
               "plateau_outline": outline,
               "inputs": {"kdeck": [str(mp), file_hash(mp)] if mp else None,
                          "results": [str(rp), file_hash(rp)] if rp else None},
               "outputs": [str(kp), str(fp)]}
    write_json_atomic(out / "post_summary.json", summary)
    return summary


def run_report(build_dir, out_dir, params=None, measured: dict | None = None) -> dict:
    """Write OUT/report (index.html, PNGs, CSV tables) for a build directory.

    Parameters
    ----------
    build_dir : the build directory OUT
    out_dir : report directory (normally OUT/report)
    params : kneeprep.post.params.ReportParams (defaults if None)
    measured : optional {label: kinematics CSV} to overlay

    Returns
    -------
    dict from :func:`kneeprep.post.report.write_report`.
    """
    from kneeprep.post.params import ReportParams
    from kneeprep.post.report import write_report

    params = params or ReportParams()
    return write_report(build_dir, out_dir, measured=measured, title=params.title, dpi=params.dpi,
                        laxity_bin_deg=params.laxity_bin_deg)

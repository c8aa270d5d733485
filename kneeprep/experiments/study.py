"""The studies' figures on one knee, computed and written beside the published numbers.

:func:`run_study` runs (1) the laxity envelopes (AP/VV/IE at 0/30/60/90 deg, intact and
ACL-deficient) with the literature comparison and (2) the PCL and hamstring sweeps in the
hamstring-loaded phase of gait, then writes ``study_comparison.csv`` / ``study_summary.json``:
one row per figure (what, condition, kneeprep value, study value, unit, note).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .laxity import run_laxity
from .runner import write_rows, write_summary
from .sweeps import STUDY_PCL_POSTERIOR_MM, run_gait_sweeps

COMPARISON_HEADER = ["figure", "condition", "kneeprep", "study", "unit", "note"]


def _sublux_note(row: dict) -> str:
    if row.get("subluxed"):
        return f"; SUBLUXED (tibia {row['max_separation_mm']:.0f} mm along superior): not a displacement effect"
    return "; the reference run subluxed: not a displacement effect" if row.get("reference_subluxed") else ""


def acl_rows(lax: dict, angle: float = 30.0) -> list[list]:
    """ACL resection vs intact under the anterior load at ``angle`` (the study: 25-30 deg)."""
    # (lists from a reused JSON summary may hold None for NaN)
    env = {(e["condition"], e["dof"]): {k: (np.asarray(v, float) if isinstance(v, (list, np.ndarray)) else v)
                                        for k, v in e.items()} for e in lax["envelopes"]}
    rows = []
    it, ad = env.get(("intact", "ap")), env.get(("acl_deficient", "ap"))
    if it is None or ad is None:
        return rows
    f = np.asarray(it["flexion_deg"])
    i = int(np.argmin(np.abs(f - angle)))
    j = int(np.argmin(np.abs(np.asarray(ad["flexion_deg"]) - f[i])))
    load = lax["loads"]["ap"]
    for key, what in (("disp_pos", "anterior tibial translation at +{L:g} N (Grood-Suntay, from the reference pose)"),
                      ("rel_pos", "anterior drawer at +{L:g} N from the unloaded pose at that angle"),
                      ("disp_zero", "unloaded anterior position at that angle")):
        rows.append([what.format(L=load) + f", {f[i]:g} deg", "intact", float(it[key][i]), None, "mm", ""])
        rows.append([what.format(L=load) + f", {f[i]:g} deg", "acl_deficient", float(ad[key][j]), None, "mm",
                     "the first study reports an increase (kinematics RMS only; no laxity number in REFERENCE.md)"])
    rows.append([f"increase of anterior translation at +{load:g} N, {f[i]:g} deg (ACL-deficient - intact)",
                 "acl_deficient - intact", float(ad["disp_pos"][j] - it["disp_pos"][i]), None, "mm", ""])
    return rows


def budget_rows(sweep_summary: dict, min_n: float = 1.0) -> list[list]:
    """Comparison rows of the sweeps' late-swing force budget of the tibia
    (``sweep_summary['force_budget']``, :func:`kneeprep.experiments.budget.run_budgets`): the
    window-mean anterior component [N] of each source's force on the tibia (tibial frame,
    + anterior) whose size reaches ``min_n``; no study figure (the second study reports none)."""
    rows = []
    w = sweep_summary.get("window_percent", [76.0, 100.0])
    for cond, b in (sweep_summary.get("force_budget") or {}).items():
        for src, v in sorted(b["sources"].items(), key=lambda kv: kv[1]["anterior_N"]):
            if abs(v["anterior_N"]) >= min_n:
                rows.append([f"force on the tibia, anterior component, gait {w[0]:g}-{w[1]:g} % mean: {src}", cond,
                             v["anterior_N"], None, "N", "force budget (tibial frame, + anterior); residual = inertia + drag"])
    return rows


def read_peer_states(path) -> dict[str, np.ndarray]:
    """A COMAK/forsim states CSV of sample_images/lenhart2015/reference_simulations (``#`` lines,
    header, numbers): column -> (n,) array."""
    import csv
    with open(path, newline="") as fh:
        rows = [r for r in csv.reader(fh) if r and not r[0].startswith("#")]
    data = np.array([[float(x) for x in r] for r in rows[1:]])
    return {h: data[:, i] for i, h in enumerate(rows[0])}


def peer_anterior_rows(base, out_dir, root=None, solver_options=None, jobs: int = 1, reuse: bool = False) -> list[list]:
    """The lenhart2015 peer anterior-laxity protocol (25 deg, anterior force 0 -> 100 N from t = 2 s
    to 3 s, the peer's own force history) through kneeprep, intact and ACL-deficient, beside the
    peer simulator's knee_tx (COMAK/forsim, reference_simulations/anterior_laxity)."""
    from ..model.assemble import LENHART2015_DIR
    from ..model.params import PeerAnteriorLaxityCase
    from .laxity import DEFAULT_CONDITIONS
    from .runner import read_table, run_many
    ref = Path(root or LENHART2015_DIR) / "reference_simulations" / "anterior_laxity"
    case = PeerAnteriorLaxityCase(name="anterior_laxity_peer", load_file=ref / "external_loads.csv")
    t_on = case.settle + case.flex_time + case.hold_time
    t_end = t_on + case.ramp_time
    runs = run_many(base, [(c, case) for c in DEFAULT_CONDITIONS], Path(out_dir), solver_options, jobs, reuse=reuse)
    rows = []
    for cond, r, fn in zip(DEFAULT_CONDITIONS, runs, ("healthy_states.csv", "acld_states.csv")):
        t = read_table(r)
        peer = read_peer_states(ref / fn)
        for when, tt in (("at load onset (0 N, 25 deg)", t_on), ("at 100 N", t_end)):
            k = float(np.interp(tt, t["time_s"], t["tf_anterior_mm"]))
            p = float(np.interp(tt, peer["time_s"], peer["knee_tx_r_mm"]))
            rows.append([f"peer anterior-laxity protocol: anterior tibial translation {when}", cond.name, k, p, "mm",
                         "study column = COMAK/forsim knee_tx_r on the same knee (reference_simulations)"])
    return rows


def run_study(base, out_dir, *, timing: str | dict = "full", laxity_flexion=(0.0, 30.0, 60.0, 90.0),
              solver_options=None, jobs: int = 1, sweeps: bool = True, laxity: bool = True,
              reuse: bool = False, peer: bool = True) -> dict:
    """Run the laxity and sweep experiments into ``out_dir/laxity`` and ``out_dir/gait_sweeps`` and
    write the side-by-side comparison (``study_comparison.csv``, ``study_summary.json``).

    ``base``: a base Model; the laxity runs use it without the patella (tibiofemoral), the sweeps
    with it (with a patella: the knee-simulator gait on the rig chain; without: the tibiofemoral
    swing-phase case).  ``reuse``: take an experiment's existing summary JSON in ``out_dir``
    instead of running it again."""
    out = Path(out_dir)
    rows, summary = [], {"experiment": "study"}
    if laxity:
        lp = out / "laxity" / "laxity_summary.json"
        if reuse and lp.is_file():
            lax = json.loads(lp.read_text())
        else:
            from .runner import drop_patella
            lax = run_laxity(drop_patella(base), out / "laxity", flexion_deg=laxity_flexion, timing=timing,
                             solver_options=solver_options, jobs=jobs, reuse=reuse)
        rows += acl_rows(lax)
        for r in lax["literature"]:
            rows.append([f"literature {r['kind']} {r['dof']} ({r['source']}, lit {r['lit_flexion_deg']:g} deg, model "
                         f"{r['model_flexion_deg']} deg)", "intact" if r["kind"] != "acl_increase" else
                         "acl_deficient - intact", r["model_value"], r["lit_value"], r["unit"], r["load"]])
        summary["laxity"] = str(out / "laxity" / "laxity_summary.json")
    if peer:
        from .runner import drop_patella
        rows += peer_anterior_rows(drop_patella(base), out / "peer_anterior_laxity", solver_options=solver_options, jobs=jobs,
                                   reuse=reuse)
    if sweeps:
        sp = out / "gait_sweeps" / "gait_sweeps_summary.json"
        if reuse and sp.is_file():
            sw = json.loads(sp.read_text())
        else:
            sw = run_gait_sweeps(base, out / "gait_sweeps", solver_options=solver_options, jobs=jobs, reuse=reuse)
        for r in sw["pcl"]:
            rows.append([f"posterior tibial displacement increase, gait {sw['window_percent'][0]:g}-"
                         f"{sw['window_percent'][1]:g} % mean", r["condition"], r["posterior_change_mm"],
                         r["study_posterior_change_mm"], "mm", "vs PCL 100 %" + _sublux_note(r)])
            rows.append(["TF contact force change, same window", r["condition"], r["contact_change_N"],
                         r["study_contact_change_N"], "N", "vs PCL 100 %" + _sublux_note(r)])
        for r in sw["hamstrings"]:
            rows.append(["reduction of posterior tibial displacement by lower hamstring force, same window",
                         r["condition"], r["posterior_reduction_mm"], r["study_posterior_reduction_mm"], "mm",
                         "vs hamstrings 100 % at PCL 15 %" + _sublux_note(r)])
        for r in sw.get("pcl_alone") or []:
            if r["pull"] in ("intact", 150.0):
                what = ("its intact load" if r["pull"] == "intact" else f"a {r['pull']:g} N posterior pull")
                rows.append([f"posterior increase if the PCL alone carried {what} (quasi-static, same window)",
                             f"pcl_residual_{r['fraction']:g}", r["increase_mm"],
                             STUDY_PCL_POSTERIOR_MM.get(round(r["fraction"], 2)), "mm", "vs PCL 100 %"])
        rows += budget_rows(sw)
        summary["gait_sweeps"] = str(out / "gait_sweeps" / "gait_sweeps_summary.json")
    write_rows(out / "study_comparison.csv", COMPARISON_HEADER, rows)
    summary["comparison"] = [dict(zip(COMPARISON_HEADER, r)) for r in rows]
    write_summary(out / "study_summary.json", summary)
    return summary

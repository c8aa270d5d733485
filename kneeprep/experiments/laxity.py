"""Laxity envelopes: AP (+-80 N), VV (+-10 N m), IE (+-8 N m) vs flexion, per condition, and their
comparison with the literature plausibility bands (kneeprep/data/literature).

An envelope at one flexion angle is the tibial displacement (Grood-Suntay, tibia relative to
femur: ``tf_anterior_mm``, ``tf_valgus_deg``, ``tf_external_deg``) at the +load and at the -load
peak.  Both are given as they are (``disp_pos``, ``disp_neg``) and relative to the unloaded pose at
the same angle just before loading (``rel_pos = disp_pos - disp_zero``, ``rel_neg``);
``total = disp_pos - disp_neg``.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import KneeprepError
from ..model.params import ConditionParams, LaxityCase
from ..post.laxity import DOFS, MAX_SEPARATION_MM, joint_separation, laxity_envelope, read_literature
from .runner import FAST_TIMING, pyplot, read_table, run_many, savefig, write_rows, write_summary

DEFAULT_FLEXION = (0.0, 30.0, 60.0, 90.0)
DEFAULT_CONDITIONS = (ConditionParams(name="intact", preset="intact"),
                      ConditionParams(name="acl_deficient", preset="acl_deficient"))
ENVELOPE_HEADER = ["condition", "dof", "flexion_deg", "load_pos", "disp_pos", "load_neg", "disp_neg", "disp_zero",
                   "rel_pos", "rel_neg", "total", "load_unit", "disp_unit", "complete", "subluxed",
                   "max_separation_mm"]
DOF_LABEL = {"ap": "anterior (+) / posterior (-) tibial translation",
             "vv": "valgus (+) / varus (-) rotation", "ie": "external (+) / internal (-) rotation"}


def laxity_cases(dofs=("ap", "vv", "ie"), flexion_deg=DEFAULT_FLEXION, magnitude: dict | None = None,
                 timing: str | dict = "full") -> list[LaxityCase]:
    """One LaxityCase per dof (all flexion angles in sequence in one run), named ``laxity_<dof>``.

    timing : "full" (the LaxityCase defaults: flex 0.5 s, hold 0.2 s, ramps 0.5 s), "fast"
        (:data:`~kneeprep.experiments.runner.FAST_TIMING`) or a dict of LaxityCase timing fields.
    magnitude : dof -> peak load (N or N m); default 80 N / 10 N m / 8 N m (REFERENCE.md)."""
    t = {} if timing == "full" else (dict(FAST_TIMING) if timing == "fast" else dict(timing))
    bad = [d for d in dofs if d not in DOFS]
    if bad:
        raise KneeprepError(f"laxity dofs {bad}: expected ap, vv, ie")
    return [LaxityCase(name=f"laxity_{d}", dof=d, flexion_deg=[float(a) for a in flexion_deg],
                       magnitude=(magnitude or {}).get(d), **t) for d in dofs]


def envelope(table: dict[str, np.ndarray], dof: str, flexion_deg=None, bin_deg: float = 5.0,
             strict: bool = True) -> dict[str, np.ndarray]:
    """Envelope of one laxity run's kinematics table.

    Parameters
    ----------
    table : kinematics table with ``tf_flexion_deg`` and the dof's load and displacement columns
    dof : "ap" | "vv" | "ie"
    flexion_deg : the test angles; when given, every one must have a +load and a -load peak
    bin_deg : flexion bin width for grouping frames (deg)
    strict : with ``flexion_deg``, a test angle without loaded frames near it (the knee did not
        hold the angle, e.g. it subluxed) raises; False gives NaN for that angle instead

    Returns
    -------
    dict of (k,) arrays: flexion_deg, load_pos, disp_pos, load_neg, disp_neg, disp_zero,
    rel_pos, rel_neg, total (mm for ap, deg for vv/ie; loads in N or N m).
    """
    env = laxity_envelope(table, dof, bin_deg=bin_deg)
    if env is None:
        raise KneeprepError(f"laxity {dof}: the table does not load this dof")
    env = dict(env)
    env["rel_pos"] = env["disp_pos"] - env["disp_zero"]
    env["rel_neg"] = env["disp_neg"] - env["disp_zero"]
    if flexion_deg is not None:
        want = np.round(np.asarray(flexion_deg, float) / bin_deg) * bin_deg
        missing = [float(a) for a, w in zip(flexion_deg, want) if not np.any(np.isclose(env["flexion_deg"], w))]
        if missing and strict:
            raise KneeprepError(f"laxity {dof}: no loaded frames near flexion {missing} deg (the knee did not "
                                f"hold its angle, or the run stopped early)")
        rows = {k: np.full(len(want), np.nan) for k in env}
        for i, w in enumerate(want):
            j = np.flatnonzero(np.isclose(env["flexion_deg"], w))
            for k in env:
                rows[k][i] = env[k][j[0]] if len(j) else np.nan
        rows["flexion_deg"] = want.astype(float)
        env = rows
    return env


def compare_literature(envelopes: list[dict], literature=None, max_angle_gap: float = 10.0) -> list[dict]:
    """Each literature value beside the model's matching quantity at the nearest test angle.

    kinds compared: total (total laxity), anterior (anterior drawer from the unloaded pose),
    internal / external (one-direction rotation from the unloaded pose), acl_increase (total
    ACL-deficient minus intact).  Rows whose nearest model angle is more than ``max_angle_gap``
    away are reported with model = None.  The literature loads differ from ours (Markolf +-200 N,
    manual KT-1000/rollimeter); the comparison is a plausibility check, not a validation."""
    lit = read_literature(literature)
    by = {(e["condition"], e["dof"]): e for e in envelopes}
    out = []
    for r in lit:
        dof, kind = r["dof"], r["kind"]
        if dof is None or kind == "other":
            continue
        cond = "intact"
        e = by.get((cond, dof))
        model, angle = None, None
        if e is not None and len(e["flexion_deg"]):
            i = int(np.argmin(np.abs(e["flexion_deg"] - r["flexion_deg"])))
            angle = float(e["flexion_deg"][i])
            if abs(angle - r["flexion_deg"]) <= max_angle_gap:
                if kind == "total":
                    model = float(e["total"][i])
                elif kind == "anterior":
                    model = float(e["rel_pos"][i])
                elif kind == "external":
                    model = float(e["rel_pos"][i])
                elif kind == "internal":
                    model = float(-e["rel_neg"][i])
                elif kind == "acl_increase":
                    a = by.get(("acl_deficient", dof))
                    if a is not None:
                        j = np.flatnonzero(np.isclose(a["flexion_deg"], angle))
                        model = float(a["total"][j[0]] - e["total"][i]) if len(j) else None
            else:
                angle = None
        ratio = None if model is None or r["value"] == 0 else model / r["value"]
        out.append({"source": r["source"].split(".")[0], "dof": dof, "kind": kind, "quantity": r["quantity"],
                    "load": r.get("load", ""), "lit_flexion_deg": r["flexion_deg"], "lit_value": r["value"],
                    "unit": r["unit"], "model_flexion_deg": angle, "model_value": model, "ratio": ratio})
    return out


def _figure(envs: list[dict], lit_rows: list[dict], path: Path) -> Path:
    """Envelopes as displacements at +load / -load (Grood-Suntay, from the reference pose), the
    intact unloaded pose dotted; literature total laxities as bars centred on the intact unloaded
    pose, one-direction values as triangles from it."""
    plt = pyplot()
    dofs = [d for d in ("ap", "vv", "ie") if any(e["dof"] == d for e in envs)]
    fig, axes = plt.subplots(1, len(dofs), figsize=(4.8 * len(dofs), 4.2), squeeze=False)
    colours = {"intact": "#1f77b4", "acl_deficient": "#d62728"}
    for ax, dof in zip(axes[0], dofs):
        zero = None
        for e in [e for e in envs if e["dof"] == dof]:
            c = colours.get(e["condition"])
            f = np.asarray(e["flexion_deg"], float)
            tag = e["condition"] + (" (subluxed)" if e.get("subluxed") else "")
            ax.plot(f, e["disp_pos"], "o-", color=c, label=f"{tag} +load")
            ax.plot(f, e["disp_neg"], "s--", color=c, label=f"{tag} -load")
            ax.fill_between(f, e["disp_neg"], e["disp_pos"], color=c, alpha=0.08)
            if e["condition"] == "intact":
                zero = (f, np.asarray(e["disp_zero"], float))
                ax.plot(f, zero[1], ":", color=c, lw=1, label="intact unloaded")
        for r in lit_rows:
            if r["dof"] != dof or zero is None or r["kind"] == "acl_increase":
                continue
            v, a = r["lit_value"], r["lit_flexion_deg"]
            z0 = float(np.interp(a, zero[0], zero[1]))
            if r["kind"] == "total":
                ax.errorbar([a], [z0], yerr=[[v / 2], [v / 2]], fmt="none", ecolor="0.35", capsize=4, lw=1.4)
            elif r["kind"] in ("anterior", "external"):
                ax.plot([a], [z0 + v], marker="^", color="0.35", ls="none")
            elif r["kind"] == "internal":
                ax.plot([a], [z0 - v], marker="v", color="0.35", ls="none")
        unit = DOFS[dof][3]
        ax.set_xlabel("flexion [deg]")
        ax.set_ylabel(f"{DOF_LABEL[dof]} [{unit}]")
        ax.set_title(f"{dof.upper()} laxity envelope")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7, loc="best")
    fig.text(0.01, -0.03, "grey: literature population means (bars: total laxity centred on the intact unloaded pose; "
             "triangles: one-direction values); their loads and devices differ from this test", fontsize=7)
    fig.tight_layout()
    return savefig(fig, path)


def run_laxity(base, out_dir, *, dofs=("ap", "vv", "ie"), flexion_deg=DEFAULT_FLEXION,
               conditions=DEFAULT_CONDITIONS, timing: str | dict = "full", magnitude: dict | None = None,
               solver_options: dict | None = None, jobs: int = 1, literature=None, reuse: bool = False,
               max_separation_mm: float = MAX_SEPARATION_MM) -> dict:
    """Laxity envelopes for each condition x dof, with the literature comparison.

    Parameters
    ----------
    base : base Model (no load case); see :func:`kneeprep.experiments.runner.load_base_model`
    out_dir : output folder
    dofs, flexion_deg, timing, magnitude : see :func:`laxity_cases`
    conditions : ConditionParams (expanded)
    solver_options : SolverParams overrides; jobs : worker processes; reuse : keep finished runs
    max_separation_mm : a run whose tibia moves more than this along the superior axis is
        flagged ``subluxed`` (its envelope is still reported; angles it did not hold are NaN)

    Returns
    -------
    dict summary, also in ``out_dir/laxity_summary.json``.  Files: ``laxity_envelopes.csv``
    (:data:`ENVELOPE_HEADER`), ``laxity_literature.csv``, ``laxity_envelopes.png`` and per run
    ``<condition>/laxity_<dof>/kinematics.csv``.
    """
    out = Path(out_dir)
    cases = laxity_cases(dofs, flexion_deg, magnitude, timing)
    pairs = [(c, k) for c in conditions for k in cases]
    runs = run_many(base, pairs, out, solver_options, jobs, reuse=reuse)
    envs, rows = [], []
    for (cond, case), info in zip(pairs, runs):
        t = read_table(info)
        e = envelope(t, case.dof, flexion_deg, strict=False)
        sep = joint_separation(t)
        e.update(condition=cond.name, dof=case.dof, complete=info["complete"], max_separation_mm=sep,
                 subluxed=bool(sep > max_separation_mm))
        envs.append(e)
        lu, du = DOFS[case.dof][2:]
        for i in range(len(e["flexion_deg"])):
            rows.append([cond.name, case.dof] + [float(e[k][i]) for k in ENVELOPE_HEADER[2:11]]
                        + [lu, du, info["complete"], e["subluxed"], sep])
    write_rows(out / "laxity_envelopes.csv", ENVELOPE_HEADER, rows)
    lit = compare_literature(envs, literature)
    lh = list(lit[0]) if lit else ["source"]
    write_rows(out / "laxity_literature.csv", lh, [[r[k] for k in lh] for r in lit])
    fig = _figure(envs, lit, out / "laxity_envelopes.png")
    summary = {"experiment": "laxity", "dofs": list(dofs), "flexion_deg": [float(a) for a in flexion_deg],
               "conditions": [c.name for c in conditions], "timing": timing,
               "loads": {c.dof: (c.magnitude if c.magnitude is not None else {"ap": 80.0, "vv": 10.0, "ie": 8.0}[c.dof])
                         for c in cases},
               "envelopes": [{k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in e.items()} for e in envs],
               "literature": lit, "runs": runs,
               "files": [str(out / "laxity_envelopes.csv"), str(out / "laxity_literature.csv"), str(fig)]}
    write_summary(out / "laxity_summary.json", summary)
    return summary

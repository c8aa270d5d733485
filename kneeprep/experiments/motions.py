"""Motion experiments: passive flexion, the knee-simulator gait and the lenhart2015 dynamic-MRI
flexion protocol, each for a list of conditions, with kinematics figures and a JSON summary."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..model.params import ConditionParams, DynamicMRICase, GaitCase, PassiveFlexionCase
from .runner import pyplot, read_table, run_many, savefig, write_summary

INTACT = (ConditionParams(name="intact", preset="intact"),)
#: gait profile with a hamstring force (assumed shape and size, see its header)
HAMSTRING_PROFILE = Path(__file__).resolve().parent / "data" / "gait_profile_hamstrings.csv"
TF_PLOT = ("tf_valgus_deg", "tf_external_deg", "tf_anterior_mm", "tf_lateral_mm", "tf_superior_mm")


def gait_percent(table: dict[str, np.ndarray], settle: float, cycle_time: float) -> np.ndarray:
    """Percent of the gait cycle of each frame (negative during the settle step)."""
    return (np.asarray(table["time_s"], float) - settle) / cycle_time * 100.0


def _kin_figure(tables: dict[str, dict], x_of, xlabel: str, title: str, path: Path, extra=("tf_contact_N",)) -> Path:
    plt = pyplot()
    cols = list(TF_PLOT) + [c for c in extra if any(c in t for t in tables.values())]
    n = len(cols)
    ncol = 3
    nrow = (n + ncol - 1) // ncol
    fig, axes = plt.subplots(nrow, ncol, figsize=(4.2 * ncol, 3.0 * nrow), squeeze=False)
    cmap = plt.get_cmap("viridis")
    names = list(tables)
    for j, (name, t) in enumerate(tables.items()):
        x = x_of(t)
        keep = x >= 0 if xlabel.startswith("gait") else np.ones(len(x), bool)
        colour = {"intact": "#1f77b4", "acl_deficient": "#d62728", "measured": "k"}.get(name, cmap(j / max(1, len(names) - 1)))
        for ax, c in zip(axes.flat, cols):
            if c in t:
                ax.plot(x[keep], t[c][keep], color=colour, lw=1.3, label=name)
    for ax, c in zip(axes.flat, cols):
        ax.set_title(c, fontsize=9)
        ax.set_xlabel(xlabel, fontsize=8)
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[n:]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    return savefig(fig, path)


def _summ(out: Path, name: str, runs, tables, extra: dict) -> dict:
    ranges = {r["condition"]: {c: [float(np.nanmin(t[c])), float(np.nanmax(t[c]))] for c in TF_PLOT if c in t}
              for r, t in zip(runs, tables.values())}
    s = {"experiment": name, "runs": runs, "ranges": ranges, **extra}
    write_summary(out / f"{name}_summary.json", s)
    return s


def run_passive_flexion(base, out_dir, *, conditions=INTACT, max_flexion_deg: float = 90.0, flex_time: float = 2.0,
                        solver_options=None, jobs: int = 1) -> dict:
    """Passive flexion 0 -> ``max_flexion_deg`` per condition: kinematics vs flexion.

    Files: ``<condition>/passive_flexion/kinematics.csv``, ``passive_flexion.png``,
    ``passive_flexion_summary.json`` (returned)."""
    out = Path(out_dir)
    case = PassiveFlexionCase(name="passive_flexion", max_flexion_deg=max_flexion_deg, flex_time=flex_time)
    runs = run_many(base, [(c, case) for c in conditions], out, solver_options, jobs)
    tables = {r["condition"]: read_table(r) for r in runs}
    fig = _kin_figure(tables, lambda t: t["tf_flexion_deg"], "flexion [deg]", "Passive flexion", out / "passive_flexion.png")
    return _summ(out, "passive_flexion", runs, tables, {"max_flexion_deg": max_flexion_deg, "figure": str(fig)})


def run_gait(base, out_dir, *, conditions=INTACT, profile=None, cycle_time: float = 1.0, settle: float = 0.2,
             solver_options=None, jobs: int = 1) -> dict:
    """Knee-simulator gait (one cycle) per condition: kinematics and contact vs % cycle.

    ``profile``: gait profile CSV (default: :data:`HAMSTRING_PROFILE`, the default kneeprep
    profile plus an assumed hamstring force).  The base model needs a patella.  The case is the
    rig chain (kneeprep.model.loads.gait_case) with the quadriceps excursion calibrated per
    condition (:class:`kneeprep.experiments.gait.CalibratedGaitCase`, 4 iterations).
    Files: ``<condition>/gait/kinematics.csv``, ``gait.png``, ``gait_summary.json``."""
    from .gait import CalibratedGaitCase
    out = Path(out_dir)
    g = GaitCase(name="gait", profile=profile or HAMSTRING_PROFILE, cycle_time=cycle_time, settle=settle)
    case = CalibratedGaitCase(gait=g, iterations=4, solver_options=solver_options, name="gait")
    runs = run_many(base, [(c, case) for c in conditions], out, solver_options, jobs)
    tables = {r["condition"]: read_table(r) for r in runs}
    fig = _kin_figure(tables, lambda t: gait_percent(t, settle, cycle_time), "gait cycle [%]", "Knee-simulator gait",
                      out / "gait.png", extra=("tf_contact_N", "quadriceps_N", "tf_flexion_deg"))
    return _summ(out, "gait", runs, tables, {"profile": str(g.profile), "figure": str(fig)})


def run_dynamic_mri(base, out_dir, protocol, *, conditions=INTACT, measured=None, solver_options=None,
                    jobs: int = 1) -> dict:
    """The lenhart2015 dynamic-MRI flexion protocol (``protocol`` = kfec_*.csv) per condition,
    with the measured trial (``measured`` = *_body_transformations.sto or kinematics CSV)
    overlaid when given.  Files: ``<condition>/dynamic_mri/kinematics.csv``, ``dynamic_mri.png``,
    ``dynamic_mri_summary.json`` (with the RMS difference per TF column against the measured
    trial, frames matched by flexion angle, when one is given)."""
    out = Path(out_dir)
    case = DynamicMRICase(name="dynamic_mri", protocol=Path(protocol))
    runs = run_many(base, [(c, case) for c in conditions], out, solver_options, jobs)
    tables = {r["condition"]: read_table(r) for r in runs}
    extra = {"protocol": str(protocol)}
    if measured is not None:
        from ..post.tables import read_csv, sto_kinematics
        m = sto_kinematics(measured) if str(measured).endswith(".sto") else read_csv(measured)
        tables_plot = {**tables, "measured": m}
        rms = {}
        for name, t in tables.items():
            settle_end = case.settle
            sim = {c: np.asarray(t[c])[np.asarray(t["time_s"]) >= settle_end] for c in TF_PLOT + ("tf_flexion_deg",)}
            order = np.argsort(sim["tf_flexion_deg"])
            rms[name] = {}
            for c in TF_PLOT:
                # compare at the measured frames' flexion angles (the loading half of the simulated trial)
                mf, mv = np.asarray(m["tf_flexion_deg"]), np.asarray(m[c])
                inside = (mf >= sim["tf_flexion_deg"].min()) & (mf <= sim["tf_flexion_deg"].max())
                if inside.sum() < 2:
                    continue
                sv = np.interp(mf[inside], sim["tf_flexion_deg"][order], sim[c][order])
                rms[name][c] = float(np.sqrt(np.mean((sv - mv[inside]) ** 2)))
        extra["rms_vs_measured"] = rms
        extra["measured"] = str(measured)
    else:
        tables_plot = tables
    fig = _kin_figure(tables_plot, lambda t: t["tf_flexion_deg"], "flexion [deg]", "Dynamic-MRI protocol",
                      out / "dynamic_mri.png", extra=())
    return _summ(out, "dynamic_mri", runs, tables, {**extra, "figure": str(fig)})

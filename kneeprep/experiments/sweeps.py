"""Condition sweeps: intact vs ACL-deficient, PCL residual stiffness 100 % -> 15 %, hamstring force
100 % -> 60 % at PCL 15 %, and the hamstring-loaded phase of gait in which the second study
(REFERENCE.md) measured their effect.

The second study's quantities, computed here per condition over a window of the gait cycle
(default 76-100 %, the second half of swing):

* posterior tibial displacement change: ``-(mean tf_anterior_mm - mean of the reference
  condition)`` [mm] (positive = the tibia sits more posteriorly);
* TF contact force change: mean ``tf_medial_contact_N + tf_lateral_contact_N`` minus the
  reference's [N].

Reference condition: the PCL sweep's 100 % (= intact) for PCL residuals; the 100 % hamstring
condition at PCL 15 % for the hamstring sweep.

The load case: on a model with a patella, the knee-simulator gait on the rig chain
(:func:`kneeprep.model.loads.gait_case`) with the quadriceps excursion calibrated per condition
(:mod:`kneeprep.experiments.gait`); :class:`SwingPhaseCase` (tibiofemoral, flexion prescribed, no
quadriceps) remains for models without a patella.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import KneeprepError
from ..model.conditions import expand_conditions
from ..model.params import ConditionParams
from .runner import pyplot, read_table, run_many, savefig, write_rows, write_summary

PCL_VALUES = (1.0, 0.9, 0.8, 0.7, 0.6, 0.5, 0.4, 0.3, 0.2, 0.15)
HAMSTRING_VALUES = (1.0, 0.9, 0.8, 0.7, 0.6)
#: the second study's figures (REFERENCE.md): residual PCL fraction -> late-swing mean posterior
#: tibial displacement increase [mm] and TF contact force increase [N]; hamstring fraction at
#: PCL 15 % -> reduction of that displacement [mm]
STUDY_PCL_POSTERIOR_MM = {0.5: 1.3, 0.4: 1.5, 0.3: 3.6, 0.2: 8.0, 0.15: 10.0}
STUDY_PCL_CONTACT_N = {0.5: 70.0, 0.4: 90.0, 0.3: 190.0, 0.2: 500.0, 0.15: 500.0}
STUDY_HAMSTRING_REDUCTION_MM = {0.9: 2.5, 0.8: 3.5, 0.7: 7.3, 0.6: 7.6}
STUDY_WINDOW_PCT = (76.0, 100.0)


def sweep_conditions(kind: str, values=None, pcl_residual: float = 0.15) -> list[ConditionParams]:
    """The (unexpanded) condition list of a named sweep, as it goes into a specimen.yaml.

    kind: ``acl`` (intact, acl_deficient); ``pcl`` (preset pcl_residual swept over ``values``,
    default :data:`PCL_VALUES`, names ``pcl_residual_<value>``); ``hamstrings`` (PCL at
    ``pcl_residual`` with the hamstring load scaled by each of ``values``, default
    :data:`HAMSTRING_VALUES`, names ``pcl15_hamstrings_<value>``)."""
    if kind == "acl":
        return [ConditionParams(name="intact", preset="intact"),
                ConditionParams(name="acl_deficient", preset="acl_deficient")]
    if kind == "pcl":
        vals = [float(v) for v in (values or PCL_VALUES)]
        return [ConditionParams(name="pcl_residual", preset="pcl_residual", sweep_values=vals)]
    if kind == "hamstrings":
        vals = [float(v) for v in (values or HAMSTRING_VALUES)]
        tag = f"pcl{round(pcl_residual * 100):d}_hamstrings"
        return [ConditionParams(name=tag, preset="pcl_residual", value=float(pcl_residual),
                                sweep_target="hamstrings", sweep_values=vals)]
    raise KneeprepError(f"sweep kind {kind!r}: expected acl, pcl or hamstrings")


def sweep_value(cond: ConditionParams) -> float:
    """The swept value of an expanded sweep condition (PCL residual, or the hamstring factor)."""
    for ch in cond.changes:
        if ch.target == "hamstrings":
            return float(ch.factor)
    if cond.preset == "hamstrings" or cond.preset == "pcl_residual":
        return float(cond.value)
    if cond.preset == "acl_deficient":
        return 0.0
    return 1.0


# -- the hamstring-loaded phase of gait on the TF joint ---------------------------------------------
@dataclass
class SwingPhaseCase:
    """The end of the gait cycle on a tibiofemoral model (no quadriceps, no patella needed): after
    a settle step at the flexion of ``start_percent``, knee flexion follows the gait profile from
    ``start_percent`` to 100 % in real time, with the profile's hip vertical load (compressive,
    at the ankle along the femoral axis) and hamstring force (loads named ``hamstrings`` scaled
    by ``meta['scale_hamstrings']``, as in :func:`kneeprep.model.loads.gait_case`: on the tibia
    30 mm below and 20 mm behind the joint line centre, towards femoral-superior - 0.3 anterior).

    ``damping`` (mass-proportional, 1/s) in the swing step: the 0.27 kg lenhart2015 tibia on
    ligaments and penalty contact rings at ~1000 rad/s with no physical damping in the model;
    alpha = 100 /s makes the ringing decay with time constant 2/alpha = 20 ms while the drag on
    the tibia, alpha m v, stays below ~5 N at the ~190 mm/s of its centre of mass in late swing
    (the inertial forces of this bone are below 1 N, so the run is close to quasi-static).
    """
    name: str = "swing"
    profile: Path | None = None
    start_percent: float = 60.0
    cycle_time: float = 1.0
    settle: float = 0.3
    settle_damping: float = 500.0
    damping: float = 100.0
    output_interval: float = 0.01
    ankle_distance: float = 400.0
    kind: str = "swing_phase"

    def build(self, model, side: str):
        """A copy of the base model with this case's loads, amplitudes and steps."""
        import copy

        from ..model.loads import _flexion_load, _read_table, _smooth, _unit, directions
        from ..model.model import Amplitude, Load, Step
        from .motions import HAMSTRING_PROFILE
        path = Path(self.profile or HAMSTRING_PROFILE)
        cols = _read_table(path, ["percent", "flexion_deg", "hip_vertical_N", "hamstrings_N"])
        keep = cols["percent"] >= self.start_percent
        if keep.sum() < 2:
            raise KneeprepError(f"{path}: fewer than 2 profile rows at or after {self.start_percent} %")
        pct = cols["percent"][keep]
        t = self.settle + (pct - pct[0]) / 100.0 * self.cycle_time
        d = directions(model, side)
        amps = []

        def amp(name, values):
            ts, vs = _smooth(0.0, self.settle, 0.0, float(values[0]))
            amps.append(Amplitude(f"{self.name}_{name}", np.array(ts[:-1] + list(t)), np.array(vs[:-1] + list(values))))
            return f"{self.name}_{name}"

        scale = float(model.meta.get("scale_hamstrings", 1.0))
        ankle = d["joint_line"] - self.ankle_distance * d["superior"]
        post = d["joint_line"] - 30.0 * d["superior"] - 20.0 * d["anterior"]
        loads = [_flexion_load(d, amp("flexion", np.radians(cols["flexion_deg"][keep]))),
                 Load("hip_vertical", "force", "tibia", vector=d["femur_superior"].copy(), point=ankle, magnitude=1.0,
                      amplitude=amp("hip_vertical", cols["hip_vertical_N"][keep]), frame="global"),
                 Load("hamstrings", "force", "tibia", vector=_unit(d["femur_superior"] - 0.3 * d["anterior"]),
                      point=post, magnitude=scale, amplitude=amp("hamstrings", cols["hamstrings_N"][keep]),
                      frame="global")]
        m = copy.deepcopy(model)
        m.amplitudes += amps
        m.loads += loads
        m.steps += [Step("settle", self.settle, damping=self.settle_damping, output_interval=self.output_interval),
                    Step("swing", float(t[-1] - self.settle), damping=self.damping, output_interval=self.output_interval)]
        m.meta.update({"case": self.name, "case_kind": self.kind, "profile": str(path),
                       "gait_start_percent": repr(float(pct[0]))})
        m.name = f"{model.name}_{self.name}"
        return m

    def percent(self, time_s) -> np.ndarray:
        """Gait-cycle percent of output times (below start_percent during the settle step)."""
        return self.start_percent + (np.asarray(time_s, float) - self.settle) / self.cycle_time * 100.0


def window_means(table: dict[str, np.ndarray], percent: np.ndarray, window=STUDY_WINDOW_PCT) -> dict[str, float]:
    """Means over the gait-cycle window [%] of tf_anterior_mm, the TF contact force (medial +
    lateral) and the PCL force (PCLal_N + PCLpm_N where present); ``max_separation_mm``: the
    largest change of tf_superior_mm over the whole run (:func:`kneeprep.post.laxity.joint_separation`)
    and ``subluxed`` (it exceeds :data:`kneeprep.post.laxity.MAX_SEPARATION_MM`): such a run came
    apart and its window means are not a displacement effect."""
    from ..post.laxity import MAX_SEPARATION_MM, joint_separation
    w = (percent >= window[0]) & (percent <= window[1])
    if w.sum() < 2:
        raise KneeprepError(f"gait window {window} %: fewer than 2 output frames inside (run too short?)")
    out = {"tf_anterior_mm": float(np.mean(table["tf_anterior_mm"][w]))}
    c = [table[k] for k in ("tf_medial_contact_N", "tf_lateral_contact_N") if k in table]
    out["tf_contact_N"] = float(np.mean(np.sum(c, axis=0)[w])) if c else float("nan")
    p = [table[k] for k in ("PCLal_N", "PCLpm_N") if k in table]
    out["pcl_N"] = float(np.mean(np.sum(p, axis=0)[w])) if p else 0.0
    out["frames"] = int(w.sum())
    sep = joint_separation(table)
    out["max_separation_mm"] = sep
    out["subluxed"] = bool(sep > MAX_SEPARATION_MM)
    return out


def sweep_effects(means: dict[str, dict], values: dict[str, float], reference: str) -> list[dict]:
    """Per condition: the window means and their change from ``reference`` (posterior
    displacement increase = -(anterior - anterior_ref) [mm], contact force change [N]);
    ``reference_subluxed`` says the reference run came apart (then no change is meaningful)."""
    if reference not in means:
        raise KneeprepError(f"sweep reference condition {reference!r} was not run")
    ref = means[reference]
    rows = []
    for name, m in means.items():
        rows.append({"condition": name, "value": values[name], **m,
                     "reference_subluxed": bool(ref.get("subluxed", False)),
                     "posterior_change_mm": -(m["tf_anterior_mm"] - ref["tf_anterior_mm"]),
                     "contact_change_N": m["tf_contact_N"] - ref["tf_contact_N"]})
    return rows


#: pulls of the "PCL alone" curves drawn on the sweep figure (:func:`kneeprep.experiments.budget.pcl_alone_rows`)
FIGURE_ALONE_PULLS = ("intact", 150.0)


def alone_curve(alone: list[dict], pull) -> tuple[list[float], list[float]]:
    """The PCL-alone rows (:func:`kneeprep.experiments.budget.pcl_alone_rows`) of one ``pull`` as a
    curve: residual [%] from 100 down, posterior increase [mm] (0 at 100 %)."""
    pts = sorted(((r["fraction"] * 100, r["increase_mm"]) for r in alone if r["pull"] == pull), reverse=True)
    return [100.0] + [p[0] for p in pts], [0.0] + [p[1] for p in pts]


def _figure(rows_pcl, rows_ham, path: Path, alone=None) -> Path:
    plt = pyplot()
    panels = [(rows_pcl, "PCL residual stiffness [%]", STUDY_PCL_POSTERIOR_MM, STUDY_PCL_CONTACT_N),
              (rows_ham, "hamstring force at PCL 15 % [%]", None, None)]
    panels = [p for p in panels if p[0]]
    fig, axes = plt.subplots(len(panels), 2, figsize=(10, 3.6 * len(panels)), squeeze=False)
    for (rows, xlabel, s_post, s_con), ax2 in zip(panels, axes):
        x = np.array([r["value"] for r in rows]) * 100
        o = np.argsort(x)
        post = np.array([r["posterior_change_mm"] for r in rows])
        con = np.array([r["contact_change_N"] for r in rows])
        if s_post is None:
            post = -post           # hamstring sweep: the reduction of posterior displacement
            sy = STUDY_HAMSTRING_REDUCTION_MM
            ax2[0].set_ylabel("reduction of posterior tibial\ndisplacement vs 100 % [mm]")
        else:
            sy = s_post
            ax2[0].set_ylabel("posterior tibial displacement\nincrease vs intact [mm]")
        ax2[0].plot(x[o], post[o], "o-", label="kneeprep (lenhart2015)")
        bad = np.array([bool(r.get("subluxed") or r.get("reference_subluxed")) for r in rows])
        if bad.any():
            for a, y in ((ax2[0], post), (ax2[1], con)):
                a.plot(x[bad], y[bad], "x", color="red", ms=10, mew=2,
                       label="subluxed, or vs a subluxed reference (not a displacement)")
        ax2[0].plot(np.array(list(sy)) * 100, list(sy.values()), "s--", color="0.4", label="second study")
        if s_post is not None and alone:
            for P, ls in zip(FIGURE_ALONE_PULLS, (":", "-.")):
                xa, ya = alone_curve(alone, P)
                if len(xa) > 1:
                    lab = ("PCL alone, its intact load (quasi-static)" if P == "intact"
                           else f"PCL alone, {P:g} N pull (quasi-static)")
                    ax2[0].plot(xa, ya, ls, color="0.55", label=lab)
        ax2[1].plot(x[o], con[o], "o-", label="kneeprep (lenhart2015)")
        if s_con:
            ax2[1].plot(np.array(list(s_con)) * 100, list(s_con.values()), "s--", color="0.4", label="second study")
        ax2[1].set_ylabel("TF contact force change [N]")
        for a in ax2:
            a.set_xlabel(xlabel)
            a.grid(alpha=0.3)
            a.invert_xaxis()
        ax2[0].legend(fontsize=8)
    fig.suptitle(f"Hamstring-loaded phase (gait {STUDY_WINDOW_PCT[0]:g}-{STUDY_WINDOW_PCT[1]:g} %), window means")
    fig.tight_layout()
    return savefig(fig, path)


def _traces_figure(groups: list[tuple[str, list, dict]], case, window, path: Path) -> Path:
    """tf_anterior_mm and TF contact force vs gait % per condition, the window shaded."""
    plt = pyplot()
    fig, axes = plt.subplots(2, len(groups), figsize=(5.2 * len(groups), 6.4), squeeze=False, sharex=True)
    cmap = plt.get_cmap("viridis")
    for col, (title, conds, tables) in enumerate(groups):
        for j, c in enumerate(conds):
            t = tables.get(c.name)
            if t is None:               # a condition whose case could not be built
                continue
            pc = case.percent(t["time_s"])
            keep = pc >= case.start_percent
            colour = cmap(j / max(1, len(conds) - 1))
            lab = f"{sweep_value(c) * 100:g} %"
            axes[0][col].plot(pc[keep], t["tf_anterior_mm"][keep], color=colour, lw=1.2, label=lab)
            con = sum(t[k] for k in ("tf_medial_contact_N", "tf_lateral_contact_N") if k in t)
            axes[1][col].plot(pc[keep], np.asarray(con)[keep], color=colour, lw=1.0)
        for a in axes[:, col]:
            a.axvspan(window[0], window[1], color="0.9", zorder=0)
            a.grid(alpha=0.3)
        axes[0][col].set_title(title)
        axes[0][col].set_ylabel("tibial anterior (+) translation [mm]")
        axes[1][col].set_ylabel("TF contact force [N]")
        axes[1][col].set_xlabel("gait cycle [%]")
        axes[0][col].legend(fontsize=7, ncol=2)
    fig.tight_layout()
    return savefig(fig, path)


def _budget_figure(budgets: dict, window, path: Path, min_n: float = 1.0) -> Path:
    """Horizontal bars: window-mean anterior component of each force on the tibia per condition
    (sources reaching ``min_n`` in some condition), most posterior first."""
    plt = pyplot()
    conds = list(budgets)
    srcs = sorted({k for c in conds for k, v in budgets[c]["sources"].items() if abs(v["anterior_N"]) >= min_n},
                  key=lambda k: budgets[conds[0]]["sources"].get(k, {"anterior_N": 0.0})["anterior_N"])
    fig, ax = plt.subplots(figsize=(7.5, 0.2 * len(srcs) * len(conds) + 1.4))
    h = 0.8 / max(1, len(conds))
    y = np.arange(len(srcs))
    for j, c in enumerate(conds):
        vals = [budgets[c]["sources"].get(k, {"anterior_N": 0.0})["anterior_N"] for k in srcs]
        ax.barh(y + (j - (len(conds) - 1) / 2) * h, vals, height=h, label=c)
    ax.set_yticks(y)
    ax.set_yticklabels(srcs, fontsize=8)
    ax.invert_yaxis()
    ax.axvline(0.0, color="0.3", lw=0.8)
    ax.set_xlabel("anterior (+) component of the force on the tibia, tibial frame [N]")
    ax.set_title(f"Forces on the tibia, gait {window[0]:g}-{window[1]:g} % mean", fontsize=10)
    ax.grid(axis="x", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return savefig(fig, path)


#: late-swing rows whose flexion moment the rig's ankle flexion torque carries (the quadriceps at a
#: low tone), as in vivo: the quadriceps is silent in mid and terminal swing until ~95 % of the
#: cycle while the shank's inertia extends the knee against the hamstrings (Perry & Burnfield 2010;
#: in the subject's COMAK walking simulation the vasti stay at their lower bounds, 47 N together,
#: from 82 % through heel strike, see :data:`RIG_HAMSTRING_PROFILE`).  Running the window to 100 %
#: instead changed the PCL effect from 1.50 to 1.27 mm and slowed the calibration
#: (docs/experiments.md); after 94 % the quadriceps stays below 35 N here anyway.
SWING_WINDOW_PCT = (72.0, 94.0)
#: gait % over which the quadriceps target falls from its force at the window's start to the tone
#: (session 4): a step there (640 -> ~0 N within 2 % of the cycle) jolted the lightly loaded knee
#: and made the tibia chatter (external rotation jumping 6 deg between frames) through 72-80 %
SWING_TONE_TAPER = 6.0


#: proximal end of the rig's hamstring line, (anterior, superior) mm from the hip point in the femur
#: frame: the ischial origins of semimembranosus, semitendinosus and biceps femoris long head in
#: lenhart2015.osim (the same knee's musculoskeletal model, sample_images/lenhart2015/SOURCE.md),
#: mean weighted by their max isometric forces (1162.7 / 301.9 / 705.2 N), relative to the hip
#: joint centre in the pelvis frame = (-53.6, -41.1) mm, turned into the femur frame at 30 deg hip
#: flexion (late swing of the subject's COMAK walking simulation: 29-30 deg over 2.17-2.32 s,
#: opensim-jam walking_values.sto, see :data:`RIG_HAMSTRING_PROFILE`; 20 / 25 deg give (-64.5, -20.3)
#: / (-66.0, -14.6)).  The hamstring force then runs 6.4 deg posterior of the femoral axis instead of
#: 2.7 deg anterior of it (towards the hip centre).
LENHART2015_HAMSTRINGS_ORIGIN = (-67.0, -8.8)
#: the sweeps' rig gait profile: the default kneeprep profile plus the late-swing hamstring force of
#: the COMAK walking simulation of the lenhart2015 subject (510 N peak at 95 % of the cycle; see the
#: file's header for the source and the fitted formula)
RIG_HAMSTRING_PROFILE = Path(__file__).resolve().parent / "data" / "gait_profile_hamstrings_comak.csv"
#: the quadriceps force [N] the late-swing calibration drives to: the quadriceps nearly silent, as in
#: vivo until ~95 % of the cycle (a small tone keeps the patella seated on the displacement-
#: controlled actuator)
SWING_QUAD_TONE_N = 10.0
#: the calibration's estimate of the quadriceps force change per mm of excursion near the tone
#: [N/mm] (its steps are (F - tone) / this): 150 left the quadriceps at 33-39 N after 4 runs per
#: condition, 60 brings it to 11-13 N without overshoot (docs/experiments.md)
SWING_TONE_STIFFNESS = 60.0


def rig_gait_case(base, side: str | None = None, *, solver_options=None, iterations: int = 4, workdir=None,
                  swing_window=SWING_WINDOW_PCT, hamstrings_origin=LENHART2015_HAMSTRINGS_ORIGIN,
                  quad_tone: float = SWING_QUAD_TONE_N, tone_stiffness: float = SWING_TONE_STIFFNESS,
                  tone_taper: float = SWING_TONE_TAPER,
                  profile=None):
    """The sweeps' default case on a model with a patella: the knee-simulator gait on the rig chain
    with the hamstring profile (:data:`RIG_HAMSTRING_PROFILE`), its quadriceps excursion (and, inside
    ``swing_window``, the ankle flexion torque) calibrated once on ``base`` (seating run + 4
    iterations) and then re-calibrated per condition from there (``iterations`` runs each), as the
    rig's controllers would for each condition.  ``swing_window=None``: the quadriceps carries the
    flexion moment over the whole cycle (then it co-contracts against the hamstrings in late swing,
    pulling the tibia anteriorly, and the PCL stays slack).  ``hamstrings_origin``: see
    :data:`LENHART2015_HAMSTRINGS_ORIGIN` (None: towards the hip point); ``quad_tone`` [N]: the
    quadriceps force inside ``swing_window``, reached over its first ``tone_taper`` % (a linear
    fall from the force at the window's start, :func:`~kneeprep.experiments.gait.swing_tone_targets`); ``profile``: gait profile CSV (default
    :data:`RIG_HAMSTRING_PROFILE`; :data:`~kneeprep.experiments.motions.HAMSTRING_PROFILE` is the
    earlier assumed 300 N at 92 %)."""
    from ..model.params import GaitCase
    from .gait import CalibratedGaitCase, calibrate_excursion
    g = GaitCase(name="gait", profile=profile or RIG_HAMSTRING_PROFILE,
                 hamstrings_origin=None if hamstrings_origin is None else tuple(map(float, hamstrings_origin)))
    cal = calibrate_excursion(base, g, side, iterations=4, solver_options=solver_options, workdir=workdir,
                              swing_window=swing_window, quad_tone=quad_tone, tone_stiffness=tone_stiffness,
                              tone_taper=tone_taper)
    return CalibratedGaitCase(gait=g, iterations=iterations, initial_excursion=cal.excursion_mm,
                              initial_ankle_torque=cal.columns["ankle_flexion_Nm"], swing_window=swing_window,
                              quad_tone=quad_tone, tone_stiffness=tone_stiffness, tone_taper=tone_taper,
                              solver_options=solver_options,
                              name="gait"), cal


def run_gait_sweeps(base, out_dir, *, pcl_values=PCL_VALUES, hamstring_values=HAMSTRING_VALUES,
                    pcl_residual: float = 0.15, case=None, window=STUDY_WINDOW_PCT,
                    solver_options=None, jobs: int = 1, reuse: bool = False, budget: bool = True) -> dict:
    """PCL residual-stiffness sweep and hamstring-force sweep (at ``pcl_residual``) in the
    hamstring-loaded phase of gait, with the second study's numbers beside.

    Parameters
    ----------
    base : base Model (tibiofemoral is enough for the default :class:`SwingPhaseCase`)
    out_dir : output folder
    pcl_values : PCL residual fractions (1.0 = intact is the reference and is added if missing)
    hamstring_values : hamstring factors at ``pcl_residual`` (1.0 added if missing; empty = skip)
    case : the load case; any object with ``name``, ``build(model, side)``, ``percent(time_s)``
        and ``start_percent``.  Default: the rig gait (:func:`rig_gait_case`) when ``base`` has a
        patella, else the tibiofemoral :class:`SwingPhaseCase` (no quadriceps, so no rig)
    window : gait-cycle window [%] of the means
    budget : also write the window-mean force budget of the tibia (``force_budget.csv``,
        ``gait_sweeps_budget.png``,
        :func:`kneeprep.experiments.budget.run_budgets`) for PCL 100 % and ``pcl_residual`` (the
        case built once more per condition and run with the ankle lock's reaction recorded), and
        ``pcl_alone.csv``: the posterior displacement increase each PCL residual would give if the
        PCL alone carried its intact load, or a fixed pull (:func:`kneeprep.experiments.budget.pcl_alone_rows`,
        quasi-static, on the budget run of PCL 100 %)

    Returns
    -------
    dict summary (``gait_sweeps_summary.json``); files ``pcl_sweep.csv``,
    ``hamstring_sweep.csv``, ``gait_sweeps.png`` (window means vs the study),
    ``gait_sweeps_traces.png`` (anterior translation and contact force vs gait %), per run ``<condition>/<case>/kinematics.csv``.
    """
    out = Path(out_dir)
    calibration = None
    if case is None:
        if any(b.name == "patella" for b in base.bodies):
            out.mkdir(parents=True, exist_ok=True)
            case, cal = rig_gait_case(base, solver_options=solver_options, workdir=out / "calibration_intact")
            calibration = {"residual_Nm": cal.residual_Nm, "quad_peak_N": cal.quad_peak_N,
                           "percent": cal.percent.tolist(), "excursion_mm": cal.excursion_mm.tolist(),
                           "ankle_flexion_Nm": cal.columns["ankle_flexion_Nm"].tolist(),
                           "swing_window_percent": list(SWING_WINDOW_PCT), "profile": str(case.gait.profile),
                           "hamstrings_origin_mm": list(case.gait.hamstrings_origin or ()),
                           "quad_tone_N": case.quad_tone, "tone_stiffness_N_per_mm": case.tone_stiffness,
                           "tone_taper_percent": case.tone_taper,
                           "iterations_per_condition": case.iterations}
        else:
            case = SwingPhaseCase()
    pv = sorted({1.0, *map(float, pcl_values)}, reverse=True)
    hv = sorted({1.0, *map(float, hamstring_values)}, reverse=True) if hamstring_values else []
    pcl = expand_conditions(sweep_conditions("pcl", pv))
    ham = expand_conditions(sweep_conditions("hamstrings", hv, pcl_residual)) if hv else []
    conds = pcl + ham
    runs = run_many(base, [(c, case) for c in conds], out, solver_options, jobs, reuse=reuse)
    means, values, tables = {}, {}, {}
    for c, r in zip(conds, runs):
        values[c.name] = sweep_value(c)
        if not r.get("kinematics"):        # the case could not be built (a calibration run stopped)
            means[c.name] = {"tf_anterior_mm": float("nan"), "tf_contact_N": float("nan"), "pcl_N": float("nan"),
                             "frames": 0, "max_separation_mm": float("nan"), "subluxed": False, "failed": True}
            continue
        t = read_table(r)
        tables[c.name] = t
        means[c.name] = {**window_means(t, case.percent(t["time_s"]), window), "failed": not r["complete"]}
    ref_p = pcl[0].name
    rows_p = sweep_effects({c.name: means[c.name] for c in pcl}, values, ref_p)
    for r in rows_p:
        r["study_posterior_change_mm"] = STUDY_PCL_POSTERIOR_MM.get(round(r["value"], 2))
        r["study_contact_change_N"] = STUDY_PCL_CONTACT_N.get(round(r["value"], 2))
    rows_h = []
    if ham:
        rows_h = sweep_effects({c.name: means[c.name] for c in ham}, values, ham[0].name)
        for r in rows_h:
            r["posterior_reduction_mm"] = -r["posterior_change_mm"]
            r["study_posterior_reduction_mm"] = STUDY_HAMSTRING_REDUCTION_MM.get(round(r["value"], 2))
    files = []
    for name, rows in (("pcl_sweep.csv", rows_p), ("hamstring_sweep.csv", rows_h)):
        if rows:
            hdr = list(rows[0])
            files.append(str(write_rows(out / name, hdr, [[r[k] for k in hdr] for r in rows])))
    groups = [("PCL residual stiffness", pcl, tables)] + ([(f"hamstring force at PCL {pcl_residual * 100:g} %", ham, tables)]
                                                         if ham else [])
    files.append(str(_traces_figure(groups, case, window, out / "gait_sweeps_traces.png")))
    budgets = alone = None
    if budget:
        from .budget import run_budgets
        pick = [c for c in pcl if round(sweep_value(c), 4) in (1.0, round(float(pcl_residual), 4))]
        # the PCL-alone estimate on the reference condition's budget run (same poses, no extra run)
        fractions = sorted({round(sweep_value(c), 4) for c in pcl[1:]}, reverse=True)
        want = ({pcl[0].name: fractions}
                if fractions and any(s.structure in ("PCLal", "PCLpm") for s in base.springs) else None)
        budgets = run_budgets(base, pick, case, out, window, solver_options=solver_options, jobs=jobs, alone=want)
        alone = budgets[pcl[0].name].pop("pcl_alone", None)
        files.append(str(out / "force_budget.csv"))
        files.append(str(_budget_figure(budgets, window, out / "gait_sweeps_budget.png")))
        if alone is not None:
            hdr = list(alone[0])
            files.append(str(write_rows(out / "pcl_alone.csv", hdr, [[r[k] for k in hdr] for r in alone])))
    files.append(str(_figure(rows_p, rows_h, out / "gait_sweeps.png", alone)))
    complete = all(r["complete"] for r in runs)
    summary = {"force_budget": budgets, "pcl_alone": alone, "experiment": "gait_sweeps", "case": {k: str(v) for k, v in vars(case).items() if k != "last"},
               "calibration": calibration, "base_changes": base.meta.get("base_changes", ""),
               "window_percent": list(window), "pcl": rows_p, "hamstrings": rows_h, "runs": runs,
               "complete": complete, "files": files}
    write_summary(out / "gait_sweeps_summary.json", summary)
    return summary

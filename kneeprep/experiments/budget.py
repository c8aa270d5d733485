"""Force budget of the tibia on the rig gait: which structures carry the posterior pull.

Every force on the tibia (and fibula) resolved in the tibial anatomical frame at each output
frame (components anterior, superior; N; the force *on the tibia*):

* each ligament structure between the femur and the tibia/fibula (bundle tensions along the
  current bundle lines, summed per structure), and the patellar tendon (patella -> tibia bundles,
  ``PT``) separately;
* tibiofemoral contact, medial and lateral (force of the femur on the tibia);
* applied forces on the tibia (the hamstrings, any other ``force`` loads);
* rig joint reactions recorded while running (:func:`run_with_reactions`), e.g. the ankle lock;
* the residual: minus the sum of all of the above = the tibia's inertial force plus the
  mass-proportional drag (small in a quasi-static run; its size checks the budget).

Torques (ankle flexion / IE torques, the prescribed-flexion constraint) are couples: they put no
force on the tibia, but with the ankle point held they change the ankle reaction, so they show
up there.
"""
from __future__ import annotations

import numpy as np

from ..model.model import Model


def run_with_reactions(model: Model, joints=("ankle_joint",), controls=("knee_flexion",), **solver_options):
    """Run ``model`` and record, at every output frame, each rig joint's reaction on its body
    (force (n, 3) N, model frame) and each control load's constraint force (n,) (N, or N mm for
    a prescribed rotation: the flexion moment the constraint supplies to the tibia).

    Returns
    -------
    (Results, reactions: {joint: (n, 3)}, controls: {load: (n,)})
    """
    from ..solver import joints as jt
    from ..solver.run import run_model
    names = [L.name for L in model.loads]
    joints = [j for j in joints if any(n.startswith(j + ".") for n in names)]
    controls = [c for c in controls if c in names]
    idx = {c: names.index(c) for c in controls}
    rec = {j: [] for j in joints}
    ctl = {c: [] for c in controls}

    def on_frame(comp, t):
        for j in joints:
            rec[j].append(jt.joint_reaction(comp, j)[0])
        for c, i in idx.items():
            ctl[c].append(float(comp.loads.force[i]))

    res = run_model(model, progress=False, on_frame=on_frame, **solver_options)
    return res, {j: np.asarray(v, float).reshape(-1, 3) for j, v in rec.items()}, \
        {c: np.asarray(v, float) for c, v in ctl.items()}


def _local(T, F):
    """Anterior (x) and superior (y) components (n,), (n,) of global vectors F (n, 3) in frames T."""
    loc = np.einsum("nji,nj->ni", T[:, :3, :3], F)
    return loc[:, 0], loc[:, 1]


def tibial_force_budget(model: Model, results, reactions: dict | None = None,
                        tibia_bodies=("tibia", "fibula"), femur: str = "femur") -> dict[str, dict[str, np.ndarray]]:
    """Forces on the tibia per source, in the tibial anatomical frame (module docstring).

    Parameters
    ----------
    model, results : a run (results frames n)
    reactions : joint name -> (n, 3) reaction on the tibia [N, model frame] (from
        :func:`run_with_reactions`); recorded in the output as ``joint:<name>``

    Returns
    -------
    dict source -> {"anterior_N": (n,), "superior_N": (n,), "magnitude_N": (n,)}; sources
    ``lig:<structure>`` (femur-tibia bundles), ``lig:PT`` style keys for patella-tibia bundles
    (``tendon:<structure>``), ``contact:medial`` / ``contact:lateral`` / ``contact:other``,
    ``load:<name>``, ``joint:<name>``, and ``residual`` (minus the sum of all).
    """
    from ..post.forces import endpoint_positions
    from ..post.tables import anatomical_frames
    n = len(results.time)
    T = anatomical_frames(model, results)["tibia"]
    vec: dict[str, np.ndarray] = {}

    def add(key, F):
        vec[key] = vec.get(key, np.zeros((n, 3))) + F

    springs = {s.name: s for s in model.springs}
    for j, name in enumerate(results.spring_names):
        s = springs.get(name)
        if s is None:
            continue
        ends = (s.a, s.b)
        tib = [e for e in ends if e.body in tibia_bodies]
        if len(tib) != 1:
            continue
        other = s.b if tib[0] is s.a else s.a
        if other.body == femur:
            key = f"lig:{s.structure}"
        elif other.body == "patella":
            key = f"tendon:{s.structure}"
        else:
            key = f"spring:{s.structure}"
        d = endpoint_positions(model, results, other) - endpoint_positions(model, results, tib[0])
        L = np.linalg.norm(d, axis=1, keepdims=True)
        with np.errstate(invalid="ignore", divide="ignore"):
            u = np.where(L > 0, d / L, 0.0)
        add(key, np.nan_to_num(results.spring_forces[:, j])[:, None] * u)
    if results.contact_names and results.contact_force is not None:
        pairs = {c.name: c for c in model.contacts}
        for j, cname in enumerate(results.contact_names):
            c = pairs.get(cname)
            if c is None:
                continue
            mb, sb = c.master[0], c.slave[0]
            if femur not in (mb, sb):
                continue
            oth = sb if mb == femur else mb
            if oth not in tibia_bodies:
                continue
            f = np.nan_to_num(np.asarray(results.contact_force[:, j], float))
            f = f if sb == oth else -f
            text = " ".join([c.name, *c.master, *c.slave]).lower()
            comp = "medial" if "medial" in text and "lateral" not in text else \
                "lateral" if "lateral" in text and "medial" not in text else "other"
            add(f"contact:{comp}", f)
    if results.load_values is not None:
        loads = {ld.name: ld for ld in model.loads}
        for j, nm in enumerate(results.load_names):
            ld = loads.get(nm)
            if ld is None or ld.kind != "force" or ld.body not in tibia_bodies:
                continue
            v = np.asarray(ld.vector, float)
            if ld.frame == "global":
                vg = np.broadcast_to(v, (n, 3))
            else:
                P = results.body_poses[:, results.body_names.index(ld.frame)]
                vg = np.einsum("nij,j->ni", P[:, :3, :3], v)
            val = np.asarray(results.load_values[:, j], float).copy()
            if ld.steps:
                names = np.asarray(results.step_names, dtype=object)[np.asarray(results.step, int)]
                val[~np.isin(names, list(ld.steps))] = 0.0
            add(f"load:{nm}", vg * val[:, None])
    for jn, F in (reactions or {}).items():
        F = np.asarray(F, float)
        if F.shape != (n, 3):
            raise ValueError(f"reaction {jn!r}: shape {F.shape}, expected ({n}, 3) (one row per output frame)")
        add(f"joint:{jn}", F)
    total = np.sum(list(vec.values()), axis=0) if vec else np.zeros((n, 3))
    vec["residual"] = -total
    out = {}
    for k, F in vec.items():
        a, s = _local(T, F)
        out[k] = {"anterior_N": a, "superior_N": s, "magnitude_N": np.linalg.norm(F, axis=1)}
    return out


def window_budget(budget: dict, mask) -> dict[str, dict[str, float]]:
    """Means over the frames ``mask`` (n,) bool of each source's components (N)."""
    mask = np.asarray(mask, bool)
    return {k: {c: float(np.mean(v[c][mask])) for c in v} for k, v in budget.items()}


def _budget_one(args):
    base, cond, case, side, window, solver_options, alone = args
    from ..errors import SolverError
    from ..model.conditions import apply_condition
    try:
        m = case.build(apply_condition(base, cond), side)
        res, reac, _ = run_with_reactions(m, **(solver_options or {}))
    except SolverError:            # the condition's calibration or run stopped: no budget for it
        return None, False, None
    pct = case.percent(res.time)
    mask = (pct >= window[0]) & (pct <= window[1])
    if mask.sum() < 2:
        raise ValueError(f"force budget of {cond.name}: fewer than 2 frames in the window {window} %")
    rows = pcl_alone_rows(m, res, mask, alone) if alone else None
    return window_budget(tibial_force_budget(m, res, reac), mask), bool(res.complete), rows


def run_budgets(base: Model, conditions, case, out_dir, window, *, solver_options=None, jobs: int = 1,
                alone: dict | None = None) -> dict:
    """Window-mean force budget of the tibia (:func:`tibial_force_budget`) for each expanded
    condition, the case built per condition (e.g. the calibrated rig gait) and run once more with
    the rig joints' reactions recorded.  Writes ``out_dir/force_budget.csv`` (condition, source,
    anterior_N, superior_N, magnitude_N; window means, tibial frame, force on the tibia).
    ``alone``: condition name -> PCL residual fractions; on that condition's run also
    :func:`pcl_alone_rows` (the model needs PCL bundles).

    Returns
    -------
    dict condition name -> {"complete": bool, "sources": {source: {component: N}}}, plus
    ``"pcl_alone"`` (rows, or None if its run stopped) for the conditions named in ``alone``
    """
    from concurrent.futures import ProcessPoolExecutor
    from pathlib import Path

    from .runner import _one_thread, write_rows
    side = base.meta.get("side", "right")
    alone = alone or {}
    work = [(base, c, case, side, tuple(window), solver_options, alone.get(c.name)) for c in conditions]
    if jobs <= 1 or len(work) <= 1:
        outs = [_budget_one(w) for w in work]
    else:
        with ProcessPoolExecutor(max_workers=min(jobs, len(work)), initializer=_one_thread) as ex:
            outs = list(ex.map(_budget_one, work))
    result, rows = {}, []
    for c, (wb, complete, alone_rows) in zip(conditions, outs):
        result[c.name] = {"complete": complete, "sources": wb or {}}
        if c.name in alone:
            result[c.name]["pcl_alone"] = alone_rows
        for src, v in sorted((wb or {}).items(), key=lambda kv: kv[1]["anterior_N"]):
            rows.append([c.name, src, v["anterior_N"], v["superior_N"], v["magnitude_N"]])
    write_rows(Path(out_dir) / "force_budget.csv", ["condition", "source", "anterior_N", "superior_N", "magnitude_N"],
               rows)
    return result


def posterior_support_curve(model: Model, results, frames, shifts_mm, structures=("PCLal", "PCLpm"),
                            factor: float = 1.0, tibia_bodies=("tibia", "fibula"), femur: str = "femur") -> np.ndarray:
    """What the given ligament structures alone push back with when the tibia is moved posteriorly.

    At each of ``frames`` of ``results`` the tibia (and fibula) is translated by ``-s`` along its
    own anterior axis (tibial anatomical frame), the femur held, for each ``s`` in ``shifts_mm``;
    each bundle of ``structures`` between the femur and the tibia is re-stretched and its
    Blankevoort tension (stiffness x ``factor``) resolved on the tibia's anterior axis.  A quasi-
    static check of the solver's result that uses no solver: the posterior displacement a weakened
    ligament needs to carry a given posterior pull when nothing else takes part.

    Parameters
    ----------
    frames : (f,) int, output frame indices
    shifts_mm : (m,) posterior shifts [mm] (0 = the frame's pose)
    structures : ligament structure names (bundles with one end on ``femur``)
    factor : stiffness factor (e.g. 0.15 for a PCL at 15 % residual stiffness)

    Returns
    -------
    (f, m) anterior push of those bundles on the tibia [N] (positive = resists the posterior shift)
    """
    from ..model.ligaments import blankevoort_force
    from ..post.forces import endpoint_positions
    from ..post.tables import anatomical_frames
    frames = np.atleast_1d(np.asarray(frames, int))
    shifts = np.atleast_1d(np.asarray(shifts_mm, float))
    ant = anatomical_frames(model, results)["tibia"][frames, :3, 0]        # (f, 3) tibial anterior axis
    out = np.zeros((len(frames), len(shifts)))
    sel = [s for s in model.springs if s.structure in structures
           and {s.a.body, s.b.body} & set(tibia_bodies) and femur in (s.a.body, s.b.body)]
    if not sel:
        raise ValueError(f"no femur-tibia bundles of {structures} in the model")
    for s in sel:
        tib, fem = (s.a, s.b) if s.a.body in tibia_bodies else (s.b, s.a)
        pt = endpoint_positions(model, results, tib)[frames]                  # (f, 3)
        pf = endpoint_positions(model, results, fem)[frames]
        d = pf[:, None, :] - (pt[:, None, :] - shifts[None, :, None] * ant[:, None, :])   # (f, m, 3)
        L = np.linalg.norm(d, axis=2)
        F = blankevoort_force(L / s.slack_length - 1.0, s.stiffness * factor, s.linear_strain)
        out += F * np.einsum("fmi,fi->fm", d, ant) / L
    return out


#: posterior pulls [N] of :func:`pcl_alone_rows` (the intact PCL's own push is added)
ALONE_PULLS_N = (25.0, 50.0, 100.0, 150.0, 200.0)


def pcl_alone_rows(model: Model, results, mask, fractions, pulls=ALONE_PULLS_N, max_shift_mm: float = 40.0,
                   structures=("PCLal", "PCLpm")) -> list[dict]:
    """The PCL-sweep effect when the PCL alone carries a given posterior pull (quasi-static, from
    :func:`posterior_support_curve` on the intact run's poses, no solver).

    For each residual fraction r and pull P: the mean over the frames ``mask`` of the posterior
    shift at which the r-PCL pushes back with P, minus that of the intact PCL [mm] (NaN where the
    PCL cannot reach P within ``max_shift_mm``).  ``pull`` ``"intact"``: P = the intact PCL's own
    push at each frame (the load it carries in the run), i.e. the increase if a weakened PCL
    carried the same load with no help from anything else.

    Returns
    -------
    list of {"pull": "intact" | P [N], "pull_mean_N", "fraction", "increase_mm"}
    """
    frames = np.flatnonzero(np.asarray(mask, bool))
    shifts = np.linspace(0.0, max_shift_mm, int(round(max_shift_mm / 0.05)) + 1)
    ref = posterior_support_curve(model, results, frames, shifts, structures)

    def shift_for(curve, F):
        """The first shift at which each frame's curve reaches F (linear between samples)."""
        out = np.full(len(F), np.nan)
        for i, (c, f) in enumerate(zip(curve, F)):
            hit = np.flatnonzero(c >= f)
            if not hit.size:
                continue
            j = hit[0]
            out[i] = 0.0 if j == 0 else shifts[j - 1] + (f - c[j - 1]) / (c[j] - c[j - 1]) * (shifts[j] - shifts[j - 1])
        return out

    own = ref[:, 0]
    rows = []
    for r in fractions:
        cur = float(r) * ref          # the law is linear in the stiffness: same geometry, scaled push
        for P in ("intact", *pulls):
            F = own if P == "intact" else np.full(len(frames), float(P))
            inc = shift_for(cur, F) - shift_for(ref, F)
            rows.append({"pull": P, "pull_mean_N": float(np.mean(F)), "fraction": float(r),
                         "increase_mm": float(np.mean(inc)) if np.isfinite(inc).all() else float("nan")})
    return rows

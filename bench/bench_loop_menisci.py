"""Menisci as a hidden effect: the loop on the lenhart2015 tibiofemoral knee, ACL-deficient
(where the menisci are the secondary anterior restraint: docs/solver.md measured a 37 % smaller
anterior gain with them), AP laxity +-80 N at 20 deg (fitted) and at 40 deg (held out).

The 'measured' trial is the model with deformable menisci (the `menisci` discrete effect,
horn_scale = HIDDEN, element mass scaling to 2e-5 s, SDF band 5 mm) plus noise of 0.5 deg /
0.3 mm; the candidate set holds the menisci and >= 8 others.  The loop must name the menisci
first, recover horn_scale within the stated tolerance and cut the held-out anterior RMS by
>= 60 %.  A meniscus simulation costs ~2 CPU-min (1.1 ms per increment, 110k increments), too
much for CI: this is a script (one run), its figures are in docs/loop.md.

Usage: python bench/bench_loop_menisci.py [--hidden 2.0] [--max-nfev 8] [--top-k 1] [--max-effects 1] [--workers 2]
Checks printed at the end: menisci named first and added, horn_scale within +-10 % of the hidden
value, held-out RMS cut >= 60 % in A-P, I-E and V-V.
"""
from __future__ import annotations

import argparse
import json
import resource
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

CANDIDATES = (["menisci"] + ["reference_strain_offset:" + s for s in ("PCLal", "PCLpm", "MCL", "LCL")]
              + ["contact_stiffness_scale", "contact_friction", "frame_offset", "time_lag"])


def _cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return sum(x.ru_utime + x.ru_stime for x in r)


def knee_case():
    """ACL-deficient TF lenhart2015 AP laxity model, split time between fitted and held-out phases."""
    from kneeprep.model.assemble import LENHART2015_DIR, build_lenhart2015_model
    from kneeprep.model.conditions import apply_condition
    from kneeprep.model.loads import make_case
    from kneeprep.model.params import ConditionParams, LaxityCase
    base = build_lenhart2015_model(patella=False)
    case = LaxityCase(name="ap", dof="ap", flexion_deg=[20.0, 40.0], settle=0.3, flex_time=0.2,
                      hold_time=0.05, ramp_time=0.2)
    model = apply_condition(make_case(base, case), ConditionParams(name="acld", preset="acl_deficient"))
    model.meta["meniscus_meshes"] = {k: str(LENHART2015_DIR / "meshes" / f"{k}.vtu")
                                     for k in ("medial_meniscus", "lateral_meniscus")}
    model.meta["meniscus_target_dt"] = 2e-5
    starts = np.cumsum([0.0] + [s.duration for s in model.steps])
    split = float(starts[[s.name for s in model.steps].index("flex_40deg")])
    return model, split


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--hidden", type=float, default=1.0, help="horn_scale of the hidden menisci")
    ap.add_argument("--max-nfev", type=int, default=8)
    ap.add_argument("--top-k", type=int, default=1)
    ap.add_argument("--max-effects", type=int, default=1,
                    help="rounds (1: with menisci added every further candidate run is a meniscus run)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--json", help="write the diagnosis summary here")
    a = ap.parse_args(argv)

    from kneeprep.loop.diagnose import LoopSettings, Trial, diagnose
    from kneeprep.loop.effects import REGISTRY
    from kneeprep.loop.run import CaseSimulator
    from kneeprep.loop.synthetic import synthetic_trial

    model, split = knee_case()
    opts = {"sdf_band": 5.0}
    sim = CaseSimulator({"ap": model}, {"fit": "ap", "holdout": "ap"}, "right", solver_options=opts)
    one = lambda m: CaseSimulator({"ap": m}, {"x": "ap"}, "right", solver_options=opts)([])["x"]
    men = REGISTRY["menisci"]
    t0, c0 = time.perf_counter(), _cpu()
    meas = synthetic_trial(one, model, [(men, np.array([a.hidden]))], seed=a.seed)
    t_data = time.perf_counter() - t0
    print(f"'measured' trial with menisci (horn_scale {a.hidden}): {t_data:.0f} s wall", flush=True)
    t_end = float(meas["time_s"][-1])
    trials = [Trial("fit", meas, "fit", window=(0.0, split)), Trial("holdout", meas, "holdout", window=(split, t_end))]
    cands = []
    for c in CANDIDATES:
        name, _, target = c.partition(":")
        cands.append(REGISTRY[name].with_target(target) if target else REGISTRY[name])
    t0 = time.perf_counter()
    with ProcessPoolExecutor(a.workers) as pool:
        rep = diagnose(sim, trials, cands, LoopSettings(top_k=a.top_k, max_nfev=a.max_nfev, max_effects=a.max_effects), map_fn=pool.map,
                       progress=lambda s: print("  " + s, flush=True))
    wall, cpu = time.perf_counter() - t0, _cpu() - c0
    print(f"diagnosis: {wall:.0f} s wall, {cpu:.0f} s CPU incl. the data run, {rep['n_simulations']} simulations, "
          f"{len(cands)} candidates, {a.workers} workers")
    for c in rep["rounds"][0]["candidates"]:
        key = c["effect"] + (":" + c["target"] if c["target"] else "")
        extra = ""
        if "fitted" in c:
            extra = (f"  refit {c['fit_explained_fraction']:.3f} / {c['holdout_explained_fraction']:.3f}"
                     f"  dBIC {c['bic_change']:.1f} (p={c['n_params']})  {c['fitted']}")
        print(f"  {key:36s} {c['explained_fraction']:.3f}{extra}  {c['evidence'].get('simulation_failed', '')}")
    print(f"effects added: {rep['effects_added'] or 'none'}")
    for tr in ("fit", "holdout"):
        print(f"{tr}: " + "  ".join(f"{d} {rep['before'][tr]['dofs'][d]['rms']:.2f} -> {rep['after'][tr]['dofs'][d]['rms']:.2f}"
                                    for d in rep["before"][tr]["dofs"]))
    ranked = rep["rounds"][0]["candidates"]
    added = rep["effects_added"]
    got = added[0]["params"].get("horn_scale") if added and added[0]["name"] == "menisci" else None
    checks = {"menisci named first": ranked[0]["effect"] == "menisci",
              "only menisci added": [e["name"] for e in added] == ["menisci"],
              "horn_scale within 10 %": got is not None and abs(got - a.hidden) <= 0.1 * a.hidden}
    for d in ("tf_anterior_mm", "tf_external_deg", "tf_valgus_deg"):
        b, f = rep["before"]["holdout"]["dofs"][d]["rms"], rep["after"]["holdout"]["dofs"][d]["rms"]
        checks[f"held-out {d} cut >= 60 %"] = f <= 0.4 * b
    for k, ok in checks.items():
        print(f"  {'PASS' if ok else 'FAIL'}  {k}")
    if a.json:
        out = {k: rep[k] for k in ("rounds", "effects_added", "before", "after", "n_simulations")}
        out.update(wall_s=wall, cpu_s=cpu, data_wall_s=t_data, hidden=a.hidden)
        Path(a.json).write_text(json.dumps(out, indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Benchmark: the full laxity suite of the lenhart2015 knee (rigid cartilage contact, tibiofemoral
model as `kneeprep experiment laxity` runs it): AP +-80 N, VV +-10 N m, IE +-8 N m, both
directions, at 0/30/60/90 deg flexion (the LaxityCase "full" timing: settle 0.2 s, per angle flex
0.5 s, hold 0.2 s, ramps 0.5 s; 10.8 s simulated per dof), intact.  One run per dof (the
experiment's cases, kneeprep.experiments.laxity.laxity_cases), run in ``--jobs`` worker processes
(one numba thread each).

Prints, per repeat and as medians over ``--repeat`` repeats (after a warm-up that compiles the
kernels and builds the signed-distance grids in each worker): suite wall time; per run wall,
CPU in the solver loop, increments, us per increment, output and setup time; and the envelope
totals (so a speed change that changes the answer shows).
Options: ``--target-dt`` mass scaling (default 0 = none), ``--menisci`` (deformable menisci;
slow), ``--repeat 3``, ``--jobs 2``.
Usage: python bench/bench_laxity_suite.py [--repeat 3] [--jobs 2]
"""
from __future__ import annotations

import argparse
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np

_BASE = {}


def _init(menisci: bool):
    import numba
    numba.set_num_threads(1)
    from kneeprep.experiments.runner import load_base_model
    _BASE["m"] = load_base_model("lenhart2015", patella=False, menisci=menisci)


def _run(args):
    case, target_dt, opts = args
    from kneeprep.experiments.laxity import envelope
    from kneeprep.model.loads import make_case
    from kneeprep.post.kinematics import kinematics_table
    from kneeprep.solver.run import run_model
    t0 = time.perf_counter()
    m = make_case(_BASE["m"], case)
    for s in m.steps:
        s.target_dt = target_dt
    c0 = time.process_time()
    res = run_model(m, progress=False, **opts)
    cpu = time.process_time() - c0
    wall = time.perf_counter() - t0
    e = envelope(kinematics_table(m, res, "right"), case.dof, case.flexion_deg, strict=False)
    meta = res.meta
    return {"dof": case.dof, "wall": wall, "cpu": cpu, "inc": int(meta["increments"]),
            "loop_cpu": float(meta["cpu_loop_s"]), "loop_wall": float(meta["wall_loop_s"]),
            "output": float(meta["wall_output_s"]), "solver_wall": float(meta["wall_s"]),
            "added_mass_kg": float(res.energy["mass_scaling_added_mass"][-1]) * 1e3,
            "total": [round(float(x), 2) for x in e["total"]],
            "envelope": {k: [float(x) for x in v] for k, v in e.items()},
            "max_kinetic_over_work": float(np.max(res.energy["kinetic"]) / max(abs(res.energy["external_work"][-1]), 1e-9))}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--target-dt", type=float, default=0.0)
    ap.add_argument("--menisci", action="store_true")
    ap.add_argument("--timing", default="full", help="full | fast (kneeprep.experiments.runner.FAST_TIMING)")
    ap.add_argument("--json", default=None, help="write the per-run figures of the last repeat here")
    a = ap.parse_args()
    from kneeprep.experiments.laxity import laxity_cases
    cases = laxity_cases(("ap", "vv", "ie"), (0.0, 30.0, 60.0, 90.0), timing=a.timing)
    opts = {"sdf_band": 5.0} if a.menisci else {}
    work = [(c, a.target_dt, opts) for c in cases]
    with ProcessPoolExecutor(max_workers=a.jobs, initializer=_init, initargs=(a.menisci,)) as ex:
        if a.repeat > 1:      # warm-up per worker (kernel compilation, SDF grids)
            list(ex.map(_run, [(c, a.target_dt, opts) for c in cases[:a.jobs]]))
        suites, runs = [], []
        for r in range(a.repeat):
            t = time.perf_counter()
            out = list(ex.map(_run, work))
            suites.append(time.perf_counter() - t)
            runs.append(out)
            print(f"repeat {r + 1}: suite wall {suites[-1]:.1f} s; " + "; ".join(
                f"{o['dof']} {o['wall']:.1f} s wall ({o['inc']} inc, {o['loop_cpu'] / o['inc'] * 1e6:.0f} us CPU/inc)"
                for o in out))
    if a.json:
        import json
        with open(a.json, "w") as fh:
            json.dump(runs[-1], fh, indent=1)
    print(f"\nfull laxity suite (AP, VV, IE x 0/30/60/90 deg, +-load), {a.jobs} workers, timing {a.timing}, target_dt {a.target_dt:g}"
          f"{', menisci' if a.menisci else ''}: median suite wall {np.median(suites):.1f} s over {a.repeat} "
          f"(min {min(suites):.1f}, max {max(suites):.1f})")
    for j, c in enumerate(cases):
        col = [rr[j] for rr in runs]
        med = {k: float(np.median([o[k] for o in col])) for k in ("wall", "cpu", "inc", "loop_cpu", "loop_wall",
                                                                    "output", "solver_wall", "added_mass_kg")}
        setup = med["solver_wall"] - med["loop_wall"] - med["output"]
        print(f"  {c.dof}: wall {med['wall']:.1f} s, CPU {med['cpu']:.1f} s, {med['inc']:.0f} increments, "
              f"{med['loop_cpu'] / med['inc'] * 1e6:.1f} us CPU/increment; split: loop {med['loop_wall']:.1f} s "
              f"wall ({med['loop_cpu']:.1f} s CPU), output {med['output']:.2f} s, setup {setup:.2f} s, "
              f"tables/post {med['wall'] - med['solver_wall']:.2f} s; added mass {med['added_mass_kg']:.3f} kg; "
              f"total laxity at 0/30/60/90 deg {col[-1]['total']}")


if __name__ == "__main__":
    main()

"""Gait benchmark: one knee-simulator gait cycle of the lenhart2015 knee on the rig chain
(kneeprep.model.loads.gait_case: hip sled + flexion hinge, ankle point held, 1 s cycle after a
0.2 s settle), rigid cartilage contact, patella; then the same cycle with the deformable hex
menisci when their meshes exist (sample_images/lenhart2015/meshes).

The quadriceps excursion is calibrated once first (kneeprep.experiments.gait, not timed beyond
its total); the timed run is the final gait run with that excursion (flexion held to the
profile, the quadriceps carrying the flexion moment).  Prints medians of several runs after a
warm-up: wall and process CPU, increments, the time split from the solver's meta (integration
loop incl. contact/springs/elements, output, setup), and the physical summary of the run.
Usage: python bench/bench_gait.py [--runs 3] [--iterations 3] [--no-menisci] [--target-dt 2e-5]
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np


def _summary(model, res, case):
    from kneeprep.post.tables import kinematics_table
    tab = kinematics_table(model, res, "right")
    g = tab["time_s"] >= case.settle
    E = res.energy
    rows = []
    for c in ("tf_flexion_deg", "tf_anterior_mm", "tf_external_deg", "tf_valgus_deg"):
        rows.append(f"{c} {tab[c][g].min():.2f}..{tab[c][g].max():.2f}")
    q = tab["quadriceps_N"][g]
    k = int(np.argmax(q))
    pct = (tab["time_s"][g] - case.settle) / case.cycle_time * 100
    tf = tab["tf_medial_contact_N"][g] + tab["tf_lateral_contact_N"][g]
    rows.append(f"quadriceps peak {q.max():.0f} N at {pct[k]:.0f} % (min {q.min():.0f} N)")
    rows.append(f"TF contact peak {tf.max():.0f} N (medial {tab['tf_medial_contact_N'][g].max():.0f}, lateral "
                f"{tab['tf_lateral_contact_N'][g].max():.0f}), PF contact peak {tab['pf_contact_N'][g].max():.0f} N")
    bal = E["balance"] - E["balance"][0]
    rows.append(f"energy: external work {E['external_work'][-1]:.0f} N mm, damping {E['damping'][-1]:.0f}, "
                f"kinetic {E['kinetic'][-1]:.1f}, stored {E['internal'][-1] + E['contact'][-1]:.1f}, "
                f"balance residual max {np.abs(bal).max():.1f} N mm")
    return "; ".join(rows)


def _time(model, runs, warmup=True, **opts):
    from kneeprep.errors import SolverError
    from kneeprep.solver.run import run_model

    def one():
        try:
            return run_model(model, progress=False, **opts)
        except SolverError as e:          # keep the partial results: report how far it got
            if getattr(e, "results", None) is None:
                raise
            return e.results

    if warmup:
        one()                                          # warm-up (compile, SDF)
    walls, cpus, res = [], [], None
    for _ in range(runs):
        t = time.perf_counter()
        c0 = time.process_time()
        res = one()
        walls.append(time.perf_counter() - t)
        cpus.append(time.process_time() - c0)
    return float(np.median(walls)), float(np.median(cpus)), res


def _split(res, wall):
    if "wall_loop_s" not in res.meta:
        return "(run stopped early: no time split)"
    loop = float(res.meta["wall_loop_s"])
    outp = float(res.meta["wall_output_s"])
    return (f"loop {loop:.2f} s (CPU {float(res.meta['cpu_loop_s']):.2f}), output {outp:.2f} s, "
            f"setup/compile {wall - loop - outp:.2f} s; {res.meta['increments']} increments, "
            f"{float(res.meta['cpu_loop_s']) / int(res.meta['increments']) * 1e6:.1f} us CPU/increment")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--iterations", type=int, default=3)
    ap.add_argument("--no-menisci", action="store_true")
    ap.add_argument("--menisci-runs", type=int, default=1)
    ap.add_argument("--target-dt", type=float, default=2e-5, help="mass-scaling target step with menisci [s]")
    a = ap.parse_args()
    from kneeprep.experiments.gait import calibrate_excursion, write_profile
    from kneeprep.model.assemble import LENHART2015_DIR, build_lenhart2015_model
    from kneeprep.model.loads import make_case
    from kneeprep.model.params import GaitCase

    base = build_lenhart2015_model()
    case = GaitCase(name="gait")
    tmp = Path(tempfile.mkdtemp(prefix="bench_gait_"))
    t0 = time.perf_counter()
    cal = calibrate_excursion(base, case, iterations=a.iterations, workdir=tmp)
    t_cal = time.perf_counter() - t0
    print(f"calibration: {a.iterations} iterations + seating run, {t_cal:.1f} s wall; residual flexion moment "
          f"(RMS over profile rows) per run {np.round(cal.residual_Nm, 2).tolist()} N m, quadriceps peak per run "
          f"{np.round(cal.quad_peak_N, 0).tolist()} N")
    prof = write_profile(tmp / "calibrated.csv", cal.columns, cal.excursion_mm)
    c = case.model_copy(update={"profile": prof})
    m = make_case(base, c)
    w, cpu, res = _time(m, a.runs)
    print(f"rigid gait cycle: wall {w:.2f} s, CPU {cpu:.2f} s (medians of {a.runs}); {_split(res, w)}")
    print("   " + _summary(m, res, case))
    mesh = Path(LENHART2015_DIR) / "meshes" / "medial_meniscus.vtu"
    if a.no_menisci or not mesh.is_file():
        print("menisci: skipped" + ("" if a.no_menisci else f" ({mesh} missing)"))
        return
    bm = build_lenhart2015_model(menisci=True)
    mm = make_case(bm, c)
    for s in mm.steps:
        s.target_dt = a.target_dt
    nel = sum(len(h.elements) for h in bm.hex_bodies)
    # sdf_band 5 mm: the shipped meniscus meshes start up to ~4 mm into the femoral cartilage
    # (the solver shrinks that interference away in the first step)
    w, cpu, res = _time(mm, a.menisci_runs, warmup=False, sdf_band=5.0)
    print(f"gait cycle with deformable menisci ({nel} hex elements, element mass scaling to target_dt "
          f"{a.target_dt:g} s, added mass {res.energy['mass_scaling_added_mass'][-1] * 1e3:.3f} kg): wall {w:.2f} s, "
          f"CPU {cpu:.2f} s (median of {a.menisci_runs}, no warm-up); {_split(res, w)}; complete={res.complete} "
          f"(reached t = {res.time[-1]:.3f} of {mm.total_time():.3f} s{'' if res.complete else ': ' + res.message})")
    print("   " + _summary(mm, res, case))


if __name__ == "__main__":
    main()

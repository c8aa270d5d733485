"""Loop benchmark: a diagnosis of the lenhart2015 dynamic-MRI trials over >= 8 candidate
effects, as `kneeprep loop` runs it (base run shared with the trial checks, finite-difference
sensitivities in a 2-process pool, bounded refits with a simulation budget).

Modes
  --trials passive   the passive trial alone (fitted, no hold-out): the issue's speed figure
                     ("one dynamic-MRI trial")
  --trials both      passive fitted, elastic held out: the real-data before/after

A diagnosis takes minutes, so this runs once (not a median): it prints the wall and process
CPU time, simulations, seconds per simulation, the candidates' ranking and the RMS per DOF
before and after, and writes OUT/loop/ (loop_report.json, report.html).
Usage: python bench/bench_loop.py [--trials passive|both] [--out DIR] [--max-nfev 6] [--top-k 2]
"""
from __future__ import annotations

import argparse
import resource
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SPEC = ROOT / "sample_images" / "lenhart2015" / "specimen.yaml"
STRUCTURES = ["ACLpl", "PCLal", "MCL", "LCL", "PT"]
EFFECTS = ["reference_strain_offset", "ligament_damping", "contact_stiffness_scale", "contact_friction",
           "frame_offset", "time_lag"]


def _cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return sum(x.ru_utime + x.ru_stime for x in r)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", choices=["passive", "both"], default="passive")
    ap.add_argument("--out", default="/tmp/kneeprep_bench_loop")
    ap.add_argument("--max-nfev", type=int, default=6)
    ap.add_argument("--top-k", type=int, default=2)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--structures", nargs="+", default=STRUCTURES)
    ap.add_argument("--effects", nargs="+", default=EFFECTS)
    a = ap.parse_args(argv)

    from kneeprep.formats.native import read_kdeck
    from kneeprep.layout import Layout
    from kneeprep.loop.diagnose import LoopSettings
    from kneeprep.loop.effects import candidates
    from kneeprep.loop.run import run_loop
    from kneeprep.specimen import load_specimen
    from kneeprep.stages import build

    spec = load_specimen(SPEC)
    out = Path(a.out) / ("loop_" + a.trials)
    t0 = time.perf_counter()
    build(spec, Path(a.out), until="decks")
    L = Layout.of(a.out)
    print(f"build to decks (cached after the first run): {time.perf_counter() - t0:.1f} s")
    entries = [m.model_dump(mode="json", exclude={"condition"}) for m in spec.data.measured]
    if a.trials == "passive":
        entries = [e for e in entries if e["role"] == "fit"]
    models = {c: read_kdeck(L.kdeck("intact", c)) for c in sorted({e["case"] for e in entries})}
    cands = candidates(next(iter(models.values())), a.effects, a.structures)
    print(f"{len(cands)} candidates: {[c.key for c in cands]}")
    settings = LoopSettings(max_nfev=a.max_nfev, top_k=a.top_k)
    c0, t0 = _cpu(), time.perf_counter()
    rep = run_loop(models, entries, spec.side, out, candidate_effects=cands, settings=settings,
                   workers=a.workers, progress=lambda s: print("  " + s, flush=True))
    wall, cpu = time.perf_counter() - t0, _cpu() - c0
    n = rep["n_simulations"]
    print(f"\ndiagnosis: {wall:.0f} s wall, {cpu:.0f} s CPU (all processes), {n} simulations of "
          f"{len(models)} case(s) each, {wall / n:.1f} s wall per simulation, {a.workers} workers")
    print("ranking (round 1): effect, linear explained, refit fit / held-out explained, BIC change")
    for c in rep["candidates"]:
        key = c["effect"] + (":" + c["target"] if c["target"] else "")
        extra = ""
        if "fitted" in c:
            ho = c["holdout_explained_fraction"]
            extra = (f"  refit {c['fit_explained_fraction']:.3f} / {'-' if ho is None else f'{ho:.3f}'}"
                     f"  dBIC {c['bic_change']:.1f}  {c['fitted']}")
        print(f"  {key:38s} {c['explained_fraction']:.3f}{extra}")
    print(f"effects added: {rep['effects_added'] or 'none'}")
    for name, tr in rep["trials"].items():
        print(f"{name} ({tr['role']}): RMS before -> after")
        print("   " + "  ".join(f"{d}: {v['before']['rms']:.2f} -> {v['after']['rms']:.2f}" for d, v in tr["dofs"].items()))
    print(f"report: {out / 'report.html'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Do the menisci explain the real dynamic-MRI residual?  One simulation of the lenhart2015
passive dynamic-MRI trial (kfec_inertia protocol, patella, rigid cartilage) with the `menisci`
effect switched on (horn_scale 1, element mass scaling to 2e-5 s, SDF band 5 mm), compared with
the same trial without menisci: RMS per DOF against the measured trial, before and after, with
the run times.  Not a fit (a meniscus run of the 5.2-s protocol costs ~5 CPU-min).

Usage: python bench/bench_loop_mri_menisci.py [--out /tmp/kneeprep_bench_loop]
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
SPEC = ROOT / "sample_images" / "lenhart2015" / "specimen.yaml"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="/tmp/kneeprep_bench_loop")
    a = ap.parse_args(argv)
    from kneeprep.formats.native import read_kdeck
    from kneeprep.layout import Layout
    from kneeprep.loop.diagnose import LoopSettings, residual_vector, trial_stats
    from kneeprep.loop.effects import REGISTRY
    from kneeprep.loop.run import CaseSimulator, prepare_trials
    from kneeprep.model.assemble import LENHART2015_DIR
    from kneeprep.specimen import load_specimen
    from kneeprep.stages import build

    spec = load_specimen(SPEC)
    build(spec, Path(a.out), until="decks")
    L = Layout.of(a.out)
    entry = [m.model_dump(mode="json", exclude={"condition"}) for m in spec.data.measured if m.role == "fit"][0]
    model = read_kdeck(L.kdeck("intact", entry["case"]))
    model.meta["meniscus_meshes"] = {k: str(LENHART2015_DIR / "meshes" / f"{k}.vtu")
                                     for k in ("medial_meniscus", "lateral_meniscus")}
    model.meta["meniscus_target_dt"] = 2e-5
    name = Path(entry["path"]).name
    sim = CaseSimulator({entry["case"]: model}, {name: entry["case"]}, spec.side, {"sdf_band": 5.0},
                        {name: (entry["cycle_start_s"], entry["cycle_period_s"])})
    out = {}
    for label, eff in (("without menisci", []), ("with menisci", [(REGISTRY["menisci"], np.array([1.0]))])):
        t0 = time.perf_counter()
        tables = sim.case_tables(eff)
        wall = time.perf_counter() - t0
        trials, rec = prepare_trials([entry], tables, spec.side)
        tt = sim.trial_tables(tables)
        st = trial_stats(tt, trials)[name]["dofs"]
        r = residual_vector(tt, trials, LoopSettings())
        out[label] = st
        print(f"{label}: {wall:.0f} s wall; phase {rec[name]['phase_pct']:.1f} %, flexion match "
              f"{rec[name]['flexion_rms_deg']:.2f} deg; normalised RMS {np.sqrt(np.mean(r * r)):.2f}", flush=True)
    print("DOF: RMS [max, min] without -> with menisci")
    for d in out["without menisci"]:
        b, w = out["without menisci"][d], out["with menisci"][d]
        print(f"  {d:22s} {b['rms']:.2f} [{b['max']:.1f}, {b['min']:.1f}] -> {w['rms']:.2f} [{w['max']:.1f}, {w['min']:.1f}]")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

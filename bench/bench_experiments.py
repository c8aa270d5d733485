"""Wall time of one experiment run (median of several): an AP laxity test at 30 deg with the
shortened timing on the lenhart2015 tibiofemoral model, and one swing-phase run of the gait sweeps.

    /work/venv/bin/python bench/bench_experiments.py [--repeat 3]

Prints seconds of wall time per run and per simulated second (the solver dominates).
"""
from __future__ import annotations

import argparse
import statistics
import tempfile
import time

from kneeprep.experiments.laxity import laxity_cases
from kneeprep.experiments.runner import load_base_model, run_one
from kneeprep.experiments.sweeps import SwingPhaseCase
from kneeprep.model.params import ConditionParams


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
    base = load_base_model("lenhart2015", patella=False)
    intact = ConditionParams(name="intact", preset="intact")
    lax = laxity_cases(("ap",), (30.0,), timing="fast")[0]
    swing = SwingPhaseCase()
    with tempfile.TemporaryDirectory() as d:
        run_one(base, intact, lax, d)          # compile / warm the numba cache
        for name, case in (("laxity AP 30 deg (fast)", lax), ("swing phase 60-100 %", swing)):
            walls = []
            for _ in range(a.repeat):
                t0 = time.perf_counter()
                run_one(base, intact, case, d)
                walls.append(time.perf_counter() - t0)
            sim = case.build(base, "right").total_time() if hasattr(case, "build") else \
                __import__("kneeprep.model.loads", fromlist=["make_case"]).make_case(base, case).total_time()
            med = statistics.median(walls)
            print(f"{name:<26} median {med:6.2f} s wall over {a.repeat} runs ({sim:.2f} s simulated, "
                  f"{med / sim:.1f} s wall per simulated s; min {min(walls):.2f}, max {max(walls):.2f})")


if __name__ == "__main__":
    main()

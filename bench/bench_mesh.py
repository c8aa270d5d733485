"""Benchmark: median wall time to mesh all six cartilage/meniscus structures of the pyMSKT
sample surfaces (tests/data/meshing/pymskt, or --surfaces DIR), over several runs.

    python bench/bench_mesh.py [--runs 3] [--surfaces DIR] [--frame LPS] [--workers N]

``--workers`` as MeshParams.workers (0 = automatic: one process per CPU, at most one per
structure; 1 = serial).  CPU = this process plus its worker processes.
"""
from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
import warnings
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _cpu() -> float:
    """CPU seconds of this process and of its finished child processes."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--surfaces", default=str(ROOT / "tests" / "data" / "meshing" / "pymskt"))
    ap.add_argument("--frame", default="LPS")
    ap.add_argument("--workers", type=int, default=0)
    a = ap.parse_args(argv)
    from kneeprep.geometry.mesh_params import MeshParams
    from kneeprep.geometry.mesh_stage import run_mesh
    p = MeshParams(frame=a.frame, workers=a.workers)
    times, cpus, per = [], [], {}
    for i in range(a.runs):
        with tempfile.TemporaryDirectory() as d, warnings.catch_warnings():
            warnings.simplefilter("ignore")
            t0 = time.perf_counter(); c0 = _cpu()
            res = run_mesh(a.surfaces, None, p, Path(d) / "mesh")
            times.append(time.perf_counter() - t0); cpus.append(_cpu() - c0)
            import json
            rep = json.loads(Path(res["quality"]).read_text())["structures"]
            for s, r in rep.items():
                per.setdefault(s, []).append(r["timings_s"]["total_s"])
        print(f"run {i + 1}: {times[-1]:.2f} s wall, {cpus[-1]:.2f} s CPU (with workers), "
              f"load average {os.getloadavg()[0]:.1f}")
    from kneeprep.geometry.mesh_stage import mesh_workers
    print(f"workers: {mesh_workers(p, len(per))}")
    print(f"mesh all {len(per)} structures ({a.surfaces}): median {statistics.median(times):.2f} s "
          f"over {a.runs} runs (target < 30 s on 2 cores); CPU median {statistics.median(cpus):.2f} s")
    for s, v in per.items():
        print(f"  {s:26s} median {statistics.median(v):6.2f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Mesh every structure of the two test data sets (tests/data/meshing/{pymskt,lenhart2015}) with
the default MeshParams and print the per-mesh table of docs/meshing.md (markdown rows) against
the issue-3 targets.

    python bench/mesh_table.py [--data pymskt,lenhart2015] [--structures a,b] [--out DIR]
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
import warnings
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FRAMES = {"pymskt": "LPS", "lenhart2015": "opensim"}
STRUCTURES = ["medial_tibial_cartilage", "lateral_tibial_cartilage", "patellar_cartilage",
              "medial_meniscus", "lateral_meniscus", "femoral_cartilage"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=",".join(FRAMES))
    ap.add_argument("--structures", default=",".join(STRUCTURES))
    ap.add_argument("--out", default=None, help="keep the meshes here (default: a temp dir)")
    a = ap.parse_args(argv)
    from kneeprep.geometry.mesh_params import MeshParams
    from kneeprep.geometry.mesh_stage import run_mesh
    out = Path(a.out) if a.out else Path(tempfile.mkdtemp(prefix="mesh_table_"))
    print("| data | structure | elements | inverted | SJ min | SJ p1 | AR max | mesh -> target "
          "mean / max mm | volume % | time s | targets not met |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for ds in a.data.split(","):
        for s in a.structures.split(","):
            t0 = time.perf_counter()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                r = run_mesh(ROOT / "tests" / "data" / "meshing" / ds, [s],
                             MeshParams(frame=FRAMES[ds]), out / ds / s)
            rep = json.loads(Path(r["quality"]).read_text())["structures"][s]
            q = rep["quality"]; d = rep["distance_mm"]["mesh_to_target"]
            fails = [k for k, v in rep["checks"].items() if not v]
            print(f"| {ds} | {s} | {q['n_elements']} | {q['n_inverted']} | "
                  f"{q['scaled_jacobian_min']:.3f} | {q['scaled_jacobian_p1']:.3f} | "
                  f"{q['aspect_ratio_max']:.1f} | {d['mean']:.3f} / {d['max']:.2f} | "
                  f"{100 * rep['volume_error']:+.1f} | {time.perf_counter() - t0:.1f} | "
                  f"{', '.join(fails) or '-'} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

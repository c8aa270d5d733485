"""Mesh every structure of the test data sets (tests/data/meshing/{pymskt,lenhart2015}) or of
any folder of surfaces (e.g. a build's ``surfaces/``) with the default MeshParams and print the
per-mesh table of docs/meshing.md (markdown rows) against the issue-3 targets.

    python bench/mesh_table.py [--data pymskt,lenhart2015] [--structures a,b] [--out DIR]
    python bench/mesh_table.py --surfaces results/sample_knee/surfaces --frame LPS --label sample
    python bench/mesh_table.py --data lenhart2015 --noise 1e-3 --seeds 0,1,2

``--noise S`` adds Gaussian noise of standard deviation S mm to every vertex of the target
surface (after the STL's duplicate vertices are merged, so the surface stays closed / keeps its
boundary); the bones are left as they are.  One row per (data, structure, seed).  It is how the
"noise" figures of docs/meshing.md are made: a mesh that meets a target only on the exact
surface, and misses it under 1e-3 mm of noise, sits on a knife edge.
"""
from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
import warnings
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FRAMES = {"pymskt": "LPS", "lenhart2015": "opensim"}
STRUCTURES = ["medial_tibial_cartilage", "lateral_tibial_cartilage", "patellar_cartilage",
              "medial_meniscus", "lateral_meniscus", "femoral_cartilage"]


def noisy_copy(src: Path, structure: str, sigma: float, seed: int, dst: Path) -> Path:
    """A copy of the surfaces folder ``src`` in ``dst`` whose ``<structure>.stl`` has Gaussian
    vertex noise of ``sigma`` mm (seed ``seed``); the other files are copied unchanged."""
    import numpy as np
    import trimesh
    dst.mkdir(parents=True, exist_ok=True)
    for f in src.glob("*.stl"):
        if f.stem != structure:
            shutil.copy2(f, dst / f.name)
    m = trimesh.load(src / f"{structure}.stl", file_type="stl", process=True, force="mesh")
    rng = np.random.default_rng(seed)
    v = np.asarray(m.vertices, float) + rng.normal(0.0, sigma, (len(m.vertices), 3))
    trimesh.Trimesh(v, np.asarray(m.faces), process=False).export(dst / f"{structure}.stl")
    return dst


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=",".join(FRAMES),
                    help="test data sets under tests/data/meshing (ignored with --surfaces)")
    ap.add_argument("--surfaces", default=None,
                    help="a folder of <structure>.stl (+ bones) instead of the test data")
    ap.add_argument("--frame", default="LPS", help="frame of --surfaces (LPS, RAS or opensim)")
    ap.add_argument("--label", default=None, help="name of --surfaces in the table")
    ap.add_argument("--structures", default=",".join(STRUCTURES))
    ap.add_argument("--noise", type=float, default=0.0, help="vertex noise sigma [mm]")
    ap.add_argument("--seeds", default="0", help="noise seeds, comma separated")
    ap.add_argument("--out", default=None, help="keep the meshes here (default: a temp dir)")
    a = ap.parse_args(argv)
    from kneeprep.geometry.mesh_params import MeshParams
    from kneeprep.geometry.mesh_stage import run_mesh
    out = Path(a.out) if a.out else Path(tempfile.mkdtemp(prefix="mesh_table_"))
    if a.surfaces:
        sets = [(a.label or Path(a.surfaces).resolve().parent.name, Path(a.surfaces), a.frame)]
    else:
        sets = [(ds, ROOT / "tests" / "data" / "meshing" / ds, FRAMES[ds])
                for ds in a.data.split(",")]
    seeds = [int(s) for s in a.seeds.split(",")] if a.noise > 0 else [None]
    print("| data | structure | seed | elements | inverted | SJ min | SJ p1 | AR max | mesh -> "
          "target mean / max mm | volume % | time s | targets not met |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for ds, src, frame in sets:
        for s in a.structures.split(","):
            for seed in seeds:
                tag = "exact" if seed is None else f"{seed}"
                sdir = src if seed is None else noisy_copy(
                    src, s, a.noise, seed, out / "noisy" / ds / s / tag)
                t0 = time.perf_counter()
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    r = run_mesh(sdir, [s], MeshParams(frame=frame), out / ds / s / tag)
                rep = json.loads(Path(r["quality"]).read_text())["structures"][s]
                q = rep["quality"]; d = rep["distance_mm"]["mesh_to_target"]
                fails = [k for k, v in rep["checks"].items() if not v]
                print(f"| {ds} | {s} | {tag} | {q['n_elements']} | {q['n_inverted']} | "
                      f"{q['scaled_jacobian_min']:.3f} | {q['scaled_jacobian_p1']:.3f} | "
                      f"{q['aspect_ratio_max']:.1f} | {d['mean']:.3f} / {d['max']:.2f} | "
                      f"{100 * rep['volume_error']:+.2f} | {time.perf_counter() - t0:.1f} | "
                      f"{', '.join(fails) or '-'} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

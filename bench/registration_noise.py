"""Seed-to-seed swing of the meniscus registration (S8-H4): median / max template-node
difference between the exact target and each noise seed (1e-3 mm) after the alignment and after
the non-rigid registration (run_mesh is stopped right after ``morph.nonrigid``).

    python bench/registration_noise.py CFG DATASETS STRUCTURES
    python bench/registration_noise.py base pymskt,lenhart2015,sample medial_meniscus,lateral_meniscus

CFG: "base" (the defaults) or a name made of: "stable" / "cur" / "aligned" (morph.
MENISCUS_NONRIGID_STABLE on; subsets on the template's own nodes / the current ones / the aligned
ones), "avgW" (meniscus_reg.STABLE_AVERAGE = W), "_itN" (STABLE_AVERAGE_ITERS = N), "closest"
(morph.MENISCUS_NONRIGID_CLOSEST).  "sample" is /work/notes/s8/sample_surfaces (frame LPS).
"""
import sys, warnings, tempfile
from pathlib import Path
import numpy as np
sys.path.insert(0, str(Path(__file__).resolve().parent))
from mesh_table import noisy_copy, FRAMES
from kneeprep.geometry import morph, meniscus_reg
from kneeprep.geometry.mesh_params import MeshParams
from kneeprep.geometry.mesh_stage import run_mesh

class Stop(Exception): pass
cap = {}
orig = morph.nonrigid
def wrap(X, *a, **k):
    Y = orig(X, *a, **k)
    cap["in"] = X.copy(); cap["out"] = Y.copy()
    raise Stop
morph.nonrigid = wrap

def run(src, frame, s, seed, out):
    sdir = src if seed is None else noisy_copy(src, s, 1e-3, seed, out / f"n{seed}")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            run_mesh(sdir, [s], MeshParams(frame=frame), out / f"r{seed}")
    except Exception as e:
        if not cap: raise
    r = (cap["in"], cap["out"]); cap.clear(); return r

cfg = sys.argv[1]  # e.g. base / stable / stable_avg0.5
if cfg != "base" and cfg != "closest":
    morph.MENISCUS_NONRIGID_STABLE = True
    meniscus_reg.STABLE_AVERAGE = 0.0
    if "stable" in cfg:
        meniscus_reg.STABLE_SUBSETS = True
    if "avg" in cfg:
        meniscus_reg.STABLE_AVERAGE = float(cfg.split("avg")[1].split("_")[0])
    if "_it" in cfg:
        meniscus_reg.STABLE_AVERAGE_ITERS = int(cfg.split("_it")[1].split("_")[0])
    if "aligned" in cfg:
        meniscus_reg.STABLE_SUBSETS = False; meniscus_reg.STABLE_SUBSETS_ALIGNED = True
    if "cur" in cfg:
        meniscus_reg.STABLE_SUBSETS = False
if "closest" in cfg:
    morph.MENISCUS_NONRIGID_CLOSEST = True
sets = sys.argv[2].split(",")
structs = sys.argv[3].split(",")
for ds in sets:
    if ds == "sample":
        src, frame = Path("/work/notes/s8/sample_surfaces"), "LPS"
    else:
        src, frame = Path(__file__).resolve().parents[1] / "tests" / "data" / "meshing" / ds, FRAMES[ds]
    for s in structs:
        out = Path(tempfile.mkdtemp(prefix="regdiff_"))
        a0, b0 = run(src, frame, s, None, out)
        res = []
        for seed in (0, 1, 2):
            a, b = run(src, frame, s, seed, out)
            da = np.linalg.norm(a - a0, axis=1); db = np.linalg.norm(b - b0, axis=1)
            res.append(f"s{seed} align {np.median(da):.3f}/{da.max():.3f} reg {np.median(db):.3f}/{db.max():.3f}")
        print(cfg, ds, s, " | ".join(res), flush=True)

"""The Snakemake pipeline: a dry run over two specimens, and a real run on the sample."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SNAKEFILE = ROOT / "pipelines" / "workflow" / "Snakefile"


def _snakemake(tmp_path, config: dict, *extra, timeout=3000):
    cfg = tmp_path / "config.yaml"
    import yaml
    cfg.write_text(yaml.safe_dump(config))
    env = dict(os.environ)
    env["PATH"] = str(Path(sys.executable).parent) + os.pathsep + env.get("PATH", "")
    cmd = [sys.executable, "-m", "snakemake", "-s", str(SNAKEFILE), "--configfile", str(cfg),
           "--directory", str(ROOT), *extra]
    return subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout)


def test_dry_run_two_specimens(tmp_path):
    pytest.importorskip("snakemake")
    out = tmp_path / "results"
    config = {"out": str(out), "specimens": {
        "sample_knee": "sample_images/sample_knee/specimen.yaml",
        "lenhart2015": "sample_images/lenhart2015/specimen.yaml"}}
    r = _snakemake(tmp_path, config, "-n", "--cores", "2", "--quiet", "rules")
    assert r.returncode == 0, r.stdout + r.stderr
    text = r.stdout + r.stderr
    # sample_knee: 2 conditions x 3 cases; lenhart2015: 2 conditions x 4 cases -> 14 solves, 14 posts
    counts = {}
    for line in text.splitlines():
        parts = line.split()
        if len(parts) == 2 and parts[1].isdigit():
            counts[parts[0]] = int(parts[1])
    assert counts.get("solve") == 14 and counts.get("post") == 14, text
    assert counts.get("report") == 2 and counts.get("images") == 2, text
    assert not out.exists(), "a dry run must not write results"


def test_given_config_replaces_the_bundled_one(tmp_path):
    """A lab's --configfile lists its own specimens only; Snakemake's nested merge would have added
    the bundled config's specimens to it (the real run below then also built the full sample)."""
    pytest.importorskip("snakemake")
    config = {"out": str(tmp_path / "r"), "specimens": {"sample_knee_quick": "sample_images/sample_knee/specimen_quick.yaml"}}
    r = _snakemake(tmp_path, config, "-n", "--cores", "2", "--quiet", "rules")
    assert r.returncode == 0, r.stdout + r.stderr
    counts = {p[0]: int(p[1]) for p in (ln.split() for ln in (r.stdout + r.stderr).splitlines())
              if len(p) == 2 and p[1].isdigit()}
    # one specimen, 2 conditions x 1 case
    assert counts.get("images") == 1 and counts.get("solve") == 2 and counts.get("report") == 1, counts


def test_config_names_an_undeclared_condition(tmp_path):
    pytest.importorskip("snakemake")
    config = {"out": str(tmp_path / "r"), "specimens": {"lenhart2015": "sample_images/lenhart2015/specimen.yaml"},
              "conditions": {"lenhart2015": ["pcl_20"]}}
    r = _snakemake(tmp_path, config, "-n", "--cores", "1")
    assert r.returncode != 0
    assert "pcl_20" in (r.stdout + r.stderr) and "not declared" in (r.stdout + r.stderr)


@pytest.mark.slow
def test_real_run_on_the_sample_specimen(tmp_path):
    pytest.importorskip("snakemake")
    out = tmp_path / "results"
    config = {"out": str(out), "specimens": {"sample_knee_quick": "sample_images/sample_knee/specimen_quick.yaml"}}
    r = _snakemake(tmp_path, config, "--cores", "2")
    logs = "\n".join(p.read_text()[-2000:] for p in (out / "sample_knee_quick" / "logs").glob("*.log")) \
        if (out / "sample_knee_quick" / "logs").exists() else ""
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:] + logs
    b = out / "sample_knee_quick"
    for cond in ("intact", "acl_deficient"):
        assert (b / cond / "laxity_ap" / "results.h5").exists()
        assert (b / cond / "laxity_ap" / "kinematics.csv").exists()
    assert (b / "report" / "index.html").exists()
    man = json.loads((b / "manifest.json").read_text())
    assert all(rec["status"] == "ok" for rec in man["stages"].values())
    for cond in ("intact", "acl_deficient"):
        from kneeprep.solver.results_io import read_results
        assert read_results(b / cond / "laxity_ap" / "results.h5").complete
    _check_sample_mechanics(b / "intact" / "laxity_ap" / "kinematics.csv", settle_end=0.1, hold_end=0.35)
    # the cropped tibia is registered to the atlas over the overlap only (old: 6.5 mm RMS, sideways)
    reg = json.loads((b / "assemble" / "assemble_report.json").read_text())["atlas_registration"]
    assert reg["tibia"]["rms_mm"] < 2.0 and reg["tibia"]["specimen_cap_vertices"] > 0, reg["tibia"]
    # the surfaces made from the segmented synthetic images lie on the ground-truth anatomy
    # (surfaces of the original label map, cropped to the CT field of view):
    # mean <= 0.25 mm and p95 <= 1.0 mm for every structure
    dist = _distances_to_truth(b / "surfaces", ["femur", "tibia", "fibula", "femoral_cartilage",
                                                "medial_tibial_cartilage", "lateral_tibial_cartilage"])
    for s, d in dist.items():
        assert d["mean"] <= 0.25 and d["p95"] <= 1.0, (s, d)


def _check_sample_mechanics(path: Path, settle_end: float, hold_end: float) -> None:
    """The intact sample knee in the quick AP laxity case (settle 0.1 s, flex 30 deg in 0.2 s,
    hold, +-80 N): the tibia stays seated while settling (the old atlas mapping dropped it 40 mm
    and slid it 45 mm laterally), follows the prescribed flexion, and its AP laxity is a few mm
    (literature total AP laxity at 20-30 deg: 5.5-5.8 mm, Markolf 1978, Komzak 2013)."""
    import numpy as np

    from kneeprep.post.tables import read_csv
    k = read_csv(path, allow_nan=True)
    t = k["time_s"]
    settle = t <= settle_end + 1e-9
    for c in ("tf_lateral_mm", "tf_anterior_mm", "tf_superior_mm"):
        assert np.abs(k[c][settle] - k[c][0]).max() < 3.0, (c, k[c][settle])
    for c in ("tf_valgus_deg", "tf_external_deg"):
        assert np.abs(k[c][settle] - k[c][0]).max() < 3.0, (c, k[c][settle])
    hold = int(np.argmin(np.abs(t - hold_end)))
    assert k["tf_flexion_deg"][hold] - k["tf_flexion_deg"][0] == pytest.approx(30.0, abs=1.5)
    f = k["applied_anterior_N"]
    ap = k["tf_anterior_mm"][int(np.argmax(f))] - k["tf_anterior_mm"][int(np.argmin(f))]
    assert f.max() == pytest.approx(80.0, rel=0.02) and f.min() == pytest.approx(-80.0, rel=0.02)
    assert 2.0 < ap < 12.0, ap


def _distances_to_truth(surf_dir: Path, structures: list[str]) -> dict:
    import numpy as np
    import SimpleITK as sitk

    from kneeprep.geometry.params import SurfaceParams
    from kneeprep.geometry.surfaces import label_to_surface, read_surface, surface_distance
    from kneeprep.structures import DEFAULT_LABELS
    sample = ROOT / "sample_images" / "sample_knee"
    truth = sitk.ReadImage(str(sample / "SAG_3D_DESS_RIGHT_bones_cart_men_fib-label.nrrd"))
    ct = sitk.ReadImage(str(sample / "ct.nii.gz"))
    a = sitk.GetArrayFromImage(truth)
    size = np.array(truth.GetSize())
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in size], indexing="ij"), -1).reshape(-1, 3)
    D, O, S = (np.array(truth.GetDirection()).reshape(3, 3), np.array(truth.GetOrigin()), np.array(truth.GetSpacing()))
    P = O + (idx * S) @ D.T
    Dc, Oc, Sc = (np.array(ct.GetDirection()).reshape(3, 3), np.array(ct.GetOrigin()), np.array(ct.GetSpacing()))
    q = ((P - Oc) @ Dc) / Sc
    inside = np.all((q >= 0) & (q <= np.array(ct.GetSize()) - 1), axis=1).reshape(tuple(size)).transpose(2, 1, 0)
    cropped = sitk.GetImageFromArray(np.where(inside, a, 0).astype(a.dtype))
    cropped.CopyInformation(truth)
    out = {}
    for s in structures:
        tru = label_to_surface(cropped, DEFAULT_LABELS[s], SurfaceParams(), name=s)
        out[s] = surface_distance(read_surface(surf_dir / f"{s}.stl"), tru)["symmetric"]
    return out

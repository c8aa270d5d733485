"""The Snakemake pipeline: a dry run over two specimens, and a real run on the sample."""
import json
import os
import shutil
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
    # sample_knee: 2 conditions x 1 case; lenhart2015: 2 conditions x 4 cases -> 10 solves, 10 posts
    counts = {}
    for line in text.splitlines():
        parts = line.split()
        if len(parts) == 2 and parts[1].isdigit():
            counts[parts[0]] = int(parts[1])
    assert counts.get("solve") == 10 and counts.get("post") == 10, text
    assert counts.get("report") == 2 and counts.get("images") == 2, text
    assert not out.exists(), "a dry run must not write results"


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
    # physics: without the ACL the tibia goes further forward under the same anterior load
    from kneeprep.post.tables import read_csv
    ant = {c: read_csv(b / c / "laxity_ap" / "kinematics.csv") for c in ("intact", "acl_deficient")}
    peak = {c: float(t["tf_anterior_mm"].max() - t["tf_anterior_mm"][0]) for c, t in ant.items()}
    assert peak["acl_deficient"] > peak["intact"], peak

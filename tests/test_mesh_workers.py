"""The mesh stage's worker processes (MeshParams.workers, KNEEPREP_MESH_WORKERS): the meshes
and reports do not depend on how many processes made them."""
import filecmp
import json
import warnings
from pathlib import Path

import pytest

from kneeprep.errors import MeshError
from kneeprep.geometry.mesh_params import MeshParams
from kneeprep.geometry.mesh_stage import mesh_workers, run_mesh

DATA = Path(__file__).resolve().parent / "data" / "meshing" / "pymskt"


def test_mesh_workers_rule(monkeypatch):
    monkeypatch.delenv("KNEEPREP_MESH_WORKERS", raising=False)
    assert mesh_workers(MeshParams(workers=1), 6) == 1
    assert mesh_workers(MeshParams(workers=8), 3) == 3  # at most one per structure
    assert mesh_workers(MeshParams(workers=0), 1) == 1
    monkeypatch.setenv("KNEEPREP_MESH_WORKERS", "2")
    assert mesh_workers(MeshParams(), 6) == 2
    assert mesh_workers(MeshParams(workers=1), 6) == 1  # the field wins over the environment
    monkeypatch.setenv("KNEEPREP_MESH_WORKERS", "two")
    with pytest.raises(MeshError, match="KNEEPREP_MESH_WORKERS"):
        mesh_workers(MeshParams(), 6)
    with pytest.raises(ValueError):
        MeshParams(workers=-1)


def test_parallel_meshes_equal_serial(tmp_path, monkeypatch):
    monkeypatch.delenv("KNEEPREP_MESH_WORKERS", raising=False)
    structs = ["lateral_meniscus", "medial_meniscus"]
    res = {}
    for w in (1, 2):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res[w] = run_mesh(DATA, structs, MeshParams(frame="LPS", workers=w), tmp_path / f"w{w}")
    for s in structs:
        assert filecmp.cmp(res[1]["outputs"][s], res[2]["outputs"][s], shallow=False)
    q = [json.loads(Path(res[w]["quality"]).read_text()) for w in (1, 2)]
    for d in q:
        assert list(d["structures"]) == structs  # the caller's order
        for r in d["structures"].values():
            r.pop("timings_s")
    assert q[0]["structures"] == q[1]["structures"]
    assert res[1]["warnings"] == res[2]["warnings"]


def test_error_in_a_worker_names_the_file(tmp_path):
    bad = tmp_path / "surf"
    bad.mkdir()
    for s in ("medial_meniscus", "lateral_meniscus"):
        (bad / f"{s}.stl").write_bytes((DATA / f"{s}.stl").read_bytes())
    (bad / "lateral_meniscus.stl").write_text("solid empty\nendsolid empty\n")
    out = tmp_path / "mesh"
    with pytest.raises(MeshError, match="lateral_meniscus.stl"):
        run_mesh(bad, ["medial_meniscus", "lateral_meniscus"], MeshParams(frame="LPS", workers=2),
                 out)
    assert not out.exists()  # nothing half-written

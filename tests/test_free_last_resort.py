"""The last-resort untangling (morph.FREE_LAST_RESORT): elements still inverted after the
untangling rounds get their nodes freed from the target parts, then projected back guarded."""
import importlib.util
import json
import warnings
from pathlib import Path

import numpy as np
import pytest

from kneeprep.geometry.mesh_params import MeshParams
from kneeprep.geometry.mesh_stage import run_mesh

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "tests" / "data" / "meshing" / "pymskt"


def test_freed_nodes_leave_groups_and_fixed():
    from kneeprep.geometry.morph import _freed_nodes
    # two unit hexes side by side; the second one inverted (its top face pushed below the base)
    X = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1],
                  [0, 1, 1], [2, 0, 0], [2, 1, 0], [2, 0, -1], [2, 1, -1]], float)
    el = np.array([[0, 1, 2, 3, 4, 5, 6, 7], [1, 8, 9, 2, 5, 10, 11, 6]])
    X[10] = [2, 0, -1]; X[11] = [2, 1, -1]

    class P:
        pass
    proj = P()
    f = lambda q: (q,)  # noqa: E731
    proj.groups = {"top": (np.array([4, 5, 6, 7, 10, 11]), f), "held": (np.array([8]), None)}
    proj.fixed = np.ones(12, bool)
    pr, n = _freed_nodes(proj, X, el)
    bad = {1, 8, 9, 2, 5, 10, 11, 6}
    assert n == len(bad)
    assert set(pr.groups["top"][0]) == {4, 7}  # the inverted element's nodes left the group
    assert list(pr.groups["held"][0]) == [8]  # a group without projector stays as it is
    assert set(np.flatnonzero(~pr.fixed)) == bad
    assert set(proj.groups["top"][0]) == {4, 5, 6, 7, 10, 11} and proj.fixed.all()  # a copy


@pytest.mark.slow
def test_noisy_pymskt_patella_has_no_inverted_element(tmp_path):
    """pyMSKT patellar cartilage with 1e-3 mm vertex noise (bench/mesh_table.py's noise, seed
    1) kept 2 inverted elements after the untangling rounds on the sliding fit; the last
    resort untangles them.  The closed patellar path (the default since session 11) leaves none
    there, so the sliding fit is asked for."""
    spec = importlib.util.spec_from_file_location("mesh_table", ROOT / "bench" / "mesh_table.py")
    mt = importlib.util.module_from_spec(spec); spec.loader.exec_module(mt)
    src = mt.noisy_copy(DATA, "patellar_cartilage", 1e-3, 1, tmp_path / "noisy")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = run_mesh(src, ["patellar_cartilage"],
                     MeshParams(frame="LPS", workers=1, closed_patellar_relayout=False),
                     tmp_path / "mesh")
    rep = json.loads(Path(r["quality"]).read_text())["structures"]["patellar_cartilage"]
    unt = rep["quality"]["untangle"]
    assert unt["n_inverted_final_pass_before"] > 0 and unt["nodes_freed"] > 0
    assert rep["quality"]["n_inverted"] == 0 and rep["checks"]["positive_jacobian"]
    assert any("last resort" in w for w in rep["warnings"])

"""Restarts of the morph from jittered templates (morph.morph_template over morph.morph_once;
S13-R): the jitter, and which run is kept."""
from types import SimpleNamespace

import numpy as np
import pytest

from kneeprep.errors import MeshError
from kneeprep.geometry import morph as M
from kneeprep.geometry.mesh_params import MeshParams
from kneeprep.geometry.templates import load_template

CHECKS = ["positive_jacobian", "min_scaled_jacobian", "scaled_jacobian_99pct", "aspect_ratio",
          "mean_distance", "max_distance", "volume"]


def test_jittered_template_moves_every_node_by_the_given_noise_only():
    t = load_template("patellar_cartilage")
    n0 = t.nodes.copy()
    a = M.jittered_template(t, 1e-3, 1)
    d = a.nodes - t.nodes
    assert np.array_equal(t.nodes, n0)  # the template itself is untouched
    assert np.array_equal(a.elements, t.elements) and a.node_sets.keys() == t.node_sets.keys()
    assert np.array_equal(a.element_axes, t.element_axes) and a.side == t.side
    # 3 x 1827 draws of N(0, 1e-3): the sample deviation is within 5 % of 1e-3, the mean ~ 0
    assert d.std() == pytest.approx(1e-3, rel=0.05) and abs(d.mean()) < 1e-4
    assert np.array_equal(M.jittered_template(t, 1e-3, 1).nodes, a.nodes)  # seeded
    assert not np.allclose(M.jittered_template(t, 1e-3, 2).nodes, a.nodes, atol=1e-6)


def _fake_runs(monkeypatch, unmet_per_run, fail=()):
    """morph_once replaced by a stub whose k-th call reports the targets unmet_per_run[k] as
    failed; returns the list of (template jittered?, open template jittered?) of the calls."""
    calls = []

    def once(template, target, bone=None, params=None, name=None, open_template=None):
        k = len(calls)
        if k in fail:
            calls.append("failed")
            raise MeshError(f"restart {k}: cannot align")
        calls.append((not np.array_equal(template.nodes, TPL.nodes),
                      open_template is not None and not np.array_equal(open_template.nodes,
                                                                       TPL.nodes)))
        checks = {c: c not in unmet_per_run[k] for c in CHECKS}
        return SimpleNamespace(report=dict(structure="x", checks=checks, warnings=[]), k=k)
    monkeypatch.setattr(M, "morph_once", once)
    return calls


TPL = load_template("patellar_cartilage")


def test_no_restart_when_the_first_mesh_meets_every_target(monkeypatch):
    calls = _fake_runs(monkeypatch, [set()])
    res = M.morph_template(TPL, None, params=MeshParams(restarts=2))
    assert calls == [(False, False)] and res.k == 0 and res.report["restarts"] is None


def test_restarts_stop_at_the_first_mesh_that_meets_every_target(monkeypatch):
    calls = _fake_runs(monkeypatch, [{"aspect_ratio", "max_distance"}, {"volume"}, set(),
                                     set()])
    res = M.morph_template(TPL, None, params=MeshParams(restarts=3), open_template=TPL)
    assert calls == [(False, False), (True, True), (True, True)]  # both templates jittered
    r = res.report["restarts"]
    assert res.k == 2 and r["kept"] == 2 and [x["seed"] for x in r["runs"]] == [None, 1, 2]
    assert r["runs"][0]["unmet"] == ["aspect_ratio", "max_distance"]
    assert r["runs"][2]["unmet"] == [] and r["jitter_mm"] == 1e-3
    assert any("restart 2" in w and "0 target(s) unmet instead of 2" in w
               for w in res.report["warnings"])


def test_a_restart_replaces_the_mesh_only_with_fewer_unmet_targets(monkeypatch):
    calls = _fake_runs(monkeypatch, [{"volume"}, {"aspect_ratio"}, {"volume", "max_distance"}])
    res = M.morph_template(TPL, None, params=MeshParams(restarts=2))
    assert len(calls) == 3 and res.k == 0 and res.report["restarts"]["kept"] == 0
    assert res.report["warnings"] == []
    calls = _fake_runs(monkeypatch, [{"volume", "max_distance"}, {"aspect_ratio"}, {"volume"}])
    res = M.morph_template(TPL, None, params=MeshParams(restarts=2))
    assert res.k == 1  # the tie of run 2 keeps run 1


def test_restarts_off(monkeypatch):
    calls = _fake_runs(monkeypatch, [{"volume"}])
    res = M.morph_template(TPL, None, params=MeshParams(restarts=0))
    assert len(calls) == 1 and res.report["restarts"] is None
    with pytest.raises(ValueError):
        MeshParams(restarts=-1)
    with pytest.raises(ValueError):
        MeshParams(restart_jitter=0.0)


def test_a_restart_that_raises_is_skipped(monkeypatch):
    """A restart whose morph raises MeshError is recorded with its error and skipped; the next
    one still runs, and the error of the first run itself is not caught."""
    calls = _fake_runs(monkeypatch, [{"volume"}, None, set()], fail=(1,))
    res = M.morph_template(TPL, None, params=MeshParams(restarts=2))
    r = res.report["restarts"]
    assert calls == [(False, False), "failed", (True, False)] and res.k == 2 and r["kept"] == 2
    assert r["runs"][1]["seed"] == 1 and "cannot align" in r["runs"][1]["error"]
    _fake_runs(monkeypatch, [None], fail=(0,))
    with pytest.raises(MeshError, match="restart 0"):
        M.morph_template(TPL, None, params=MeshParams(restarts=2))

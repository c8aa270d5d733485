"""The tracing engine on an analytic two-spring joint (closed-form answers).

The 'joint' is a tibia held by two linear ligaments (stiffness kA anterior-resisting,
kP posterior-resisting) under a known anterior-posterior load P(t):
    anterior displacement x = P / (kA + kP) with a toe offset per ligament slack,
    rotation theta = c * P (lever), the measured frame may carry an offset.
Effects act on the parameter dict the simulator evaluates, exactly as model effects
act on a Model; the engine must find the effect that generated the data.
"""
import numpy as np
import pytest

from kneeprep.loop.diagnose import LoopSettings, Trial, diagnose
from kneeprep.loop.effects import Effect, Param

T = np.linspace(0, 2.0, 81)


def _load(trial):
    return 80.0 * np.sin(np.pi * T) if trial == "a" else 60.0 * np.sin(2 * np.pi * T)


def _simulate_params(p, trial):
    P = _load(trial)
    k = p["kA"] * (P > 0) + p["kP"] * (P <= 0) + p.get("k_men", 0.0)
    x = P / k + p["slack"] * np.sign(P)
    rot = 0.05 * P + p["offset_rot"]
    return {"time_s": T, "tf_anterior_mm": x + p["offset_x"], "tf_external_deg": rot}


BASE = {"kA": 20.0, "kP": 30.0, "slack": 0.0, "offset_x": 0.0, "offset_rot": 0.0}


def _eff(name, key, lo, hi, null, mode, acts):
    def apply(p, v, target):
        p = dict(p)
        p[key] = p[key] * v[0] if mode == "scale" else p[key] + v[0]
        return p
    return Effect(name, name, (Param(key, "-", lo, hi, null),), kind="model", acts_on=acts, apply=apply)


CANDIDATES = [
    _eff("acl_stiffness", "kA", 0.3, 3.0, 1.0, "scale", ("tf_anterior_mm",)),
    _eff("pcl_stiffness", "kP", 0.3, 3.0, 1.0, "scale", ("tf_anterior_mm",)),
    _eff("slack", "slack", -3.0, 3.0, 0.0, "add", ("tf_anterior_mm",)),
    _eff("frame_offset_x", "offset_x", -5.0, 5.0, 0.0, "add", ("tf_anterior_mm",)),
    _eff("frame_offset_rot", "offset_rot", -5.0, 5.0, 0.0, "add", ("tf_external_deg",)),
]


def _menisci(p, v, target):
    """Discrete effect: a 'meniscus' present adds stiffness k_men [N/mm] in both directions
    (prior 2..40: once present it cannot vanish)."""
    assert "k_men" not in p, "a discrete effect is applied once"
    return dict(p) | {"k_men": v[0]}


MENISCI = Effect("menisci", "menisci present", (Param("k_men", "N/mm", 2.0, 40.0, 0.0, 1.0, start=10.0),),
                 kind="model", acts_on=("tf_anterior_mm",), apply=_menisci, discrete=True)


def simulate(effects):
    p = dict(BASE)
    for eff, v in effects:
        p = eff.apply(p, v, eff.target)
    return {tr: _simulate_params(p, tr) for tr in ("a", "b")}


def _measured(hidden: dict, seed=1):
    rng = np.random.default_rng(seed)
    p = dict(BASE) | hidden
    out = {}
    for tr in ("a", "b"):
        t = _simulate_params(p, tr)
        t["tf_anterior_mm"] = t["tf_anterior_mm"] + rng.normal(0, 0.3, T.size)
        t["tf_external_deg"] = t["tf_external_deg"] + rng.normal(0, 0.5, T.size)
        out[tr] = t
    return [Trial("a", out["a"], "fit"), Trial("b", out["b"], "holdout")]


@pytest.mark.parametrize("hidden, name, key, value, tol", [
    ({"kA": 10.0}, "acl_stiffness", "kA", 0.5, 0.05),
    ({"slack": 1.5}, "slack", "slack", 1.5, 0.15),
    ({"offset_rot": 3.0}, "frame_offset_rot", "offset_rot", 3.0, 0.3),
])
def test_engine_names_the_hidden_effect_and_recovers_it(hidden, name, key, value, tol):
    trials = _measured(hidden)
    rep = diagnose(simulate, trials, CANDIDATES, LoopSettings())
    assert rep["effects_added"], rep["rounds"]
    first = rep["effects_added"][0]
    assert first["name"] == name
    assert abs(first["params"][key] - value) <= tol
    # the held-out RMS in the DOF the effect acts on falls by at least 60 %
    dof = [c for c in CANDIDATES if c.name == name][0].acts_on[0]
    b = rep["before"]["b"]["dofs"][dof]["rms"]
    a = rep["after"]["b"]["dofs"][dof]["rms"]
    assert a <= 0.4 * b, (b, a)


def test_engine_says_no_effect_for_noise_only():
    rep = diagnose(simulate, _measured({}), CANDIDATES, LoopSettings())
    assert rep["effects_added"] == []
    assert "noise level" in rep["rounds"][0]["stopped"]


def test_engine_survives_a_candidate_whose_simulation_fails():
    def bad_apply(p, v, target):
        if v[0] != 0.0:
            raise RuntimeError("unstable time step")
        return p
    bad = Effect("unstable", "unstable", (Param("c", "-", 0.0, 1.0, 0.0),), kind="model", apply=bad_apply)
    rep = diagnose(simulate, _measured({"kA": 10.0}), CANDIDATES + [bad], LoopSettings())
    assert rep["effects_added"][0]["name"] == "acl_stiffness"
    cand = [c for c in rep["rounds"][0]["candidates"] if c["effect"] == "unstable"][0]
    assert "unstable time step" in cand["evidence"]["simulation_failed"]
    assert cand["explained_fraction"] == 0.0


def test_overlay_and_report_files(tmp_path):
    """The overlay is plain YAML with the effect and its provenance; the user's file is untouched."""
    import json

    import yaml

    from kneeprep.loop.report import write_loop_html
    from kneeprep.loop.run import write_overlay
    trials = _measured({"kA": 10.0})
    rep = diagnose(simulate, trials, CANDIDATES, LoopSettings())
    curves = {"base": rep.pop("_base_sim"), "final": rep.pop("_final_sim"), "trials": trials}
    rep.pop("_added")
    spec = tmp_path / "specimen.yaml"
    (tmp_path / "f.stl").write_text("solid f\nendsolid f\n")
    spec.write_text("specimen: {id: k, side: right}\nstructures: [femur]\nsurfaces: {files: {femur: f.stl}}\n")
    before = spec.read_text()
    report = {"trials": {n: {"role": rep["before"][n]["role"],
                             "dofs": {d: {"before": rep["before"][n]["dofs"][d], "after": rep["after"][n]["dofs"][d]}
                                      for d in rep["before"][n]["dofs"]}} for n in rep["before"]},
              "candidates": rep["rounds"][0]["candidates"], "effects_added": rep["effects_added"],
              "rounds": rep["rounds"], "n_simulations": rep["n_simulations"]}
    ov, sp = write_overlay(tmp_path, spec, report)
    data = yaml.safe_load(ov.read_text())
    assert data["effects"][0]["name"] == "acl_stiffness"
    assert abs(data["effects"][0]["params"]["kA"] - 0.5) < 0.05
    assert spec.read_text() == before
    assert yaml.safe_load(sp.read_text())["overlays"] == [str(ov)]
    from kneeprep.specimen import load_specimen
    copy = load_specimen(sp)  # the copy is a valid specimen from its own folder
    assert copy.data.surfaces.files["femur"] == (tmp_path / "f.stl").resolve()
    html = write_loop_html(tmp_path, json.loads(json.dumps(report)), curves).read_text()
    assert "acl_stiffness" in html and html.count("<img") == 2


def test_discrete_effect_is_traced_with_its_switch_counted():
    """A present/absent effect (menisci) with a parameter: named first, parameter recovered,
    and its BIC change counts two parameters (the stiffness and the switch)."""
    trials = _measured({"k_men": 15.0})
    rep = diagnose(simulate, trials, CANDIDATES + [MENISCI], LoopSettings())
    first = rep["effects_added"][0]
    assert first["name"] == "menisci" and first["discrete"] is True
    assert abs(first["params"]["k_men"] - 15.0) <= 1.5
    cand = rep["rounds"][0]["candidates"][0]
    assert cand["effect"] == "menisci" and cand["n_params"] == 2
    n = 2 * T.size   # fitted residuals: anterior and external of trial a
    assert cand["bic_change"] == pytest.approx(n * np.log(1.0 - cand["fit_explained_fraction"]) + 2 * np.log(n))
    b = rep["before"]["b"]["dofs"]["tf_anterior_mm"]["rms"]
    a = rep["after"]["b"]["dofs"]["tf_anterior_mm"]["rms"]
    assert a <= 0.4 * b, (b, a)


def test_discrete_effect_not_added_for_noise_only():
    """With noise only, a discrete candidate (whose smallest setting is a real change) is not added."""
    rep = diagnose(simulate, _measured({}), CANDIDATES + [MENISCI], LoopSettings(noise_level=0.0))
    assert rep["effects_added"] == [], rep["effects_added"]


def test_refit_backs_off_from_a_linear_estimate_the_model_cannot_run():
    """The linear estimate (slack 1.5) lies where the 'solver' fails (slack > 1.0); the refit
    halves the step from the start until the model runs, reports the failures, and still
    fits within the working range."""
    def slack_apply(p, v, target):
        if v[0] > 1.0:
            raise RuntimeError("runaway energy")
        return dict(p) | {"slack": p["slack"] + v[0]}
    fragile = Effect("slack", "slack", (Param("slack", "mm", -3.0, 3.0, 0.0, 0.3),), kind="model",
                     acts_on=("tf_anterior_mm",), apply=slack_apply)
    rep = diagnose(simulate, _measured({"slack": 1.5}), [fragile], LoopSettings(max_nfev=30))
    cand = rep["rounds"][0]["candidates"][0]
    assert cand["evidence"]["refit_failed_simulations"]["count"] >= 1
    assert "runaway energy" in cand["evidence"]["refit_failed_simulations"]["last"]
    assert 0.5 < cand["fitted"]["slack"] <= 1.0
    assert cand["fit_explained_fraction"] > 0.3

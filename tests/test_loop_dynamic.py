"""Ligament damping as a hidden effect, traced from dynamic trials of the lenhart2015 knee.

Damping is invisible in quasi-static laxity (docs/loop.md), so the 'measured' trials come
from a dynamic drawer protocol (kneeprep.loop.synthetic.drawer_pulse_case): at 20 and
40 deg flexion the tibia, loaded with a shank-and-foot sized mass (3.5 kg), gets +-80 N
force steps (20 ms rise) with the numerical mass damping off, so its ringing is damped
only by what the model dissipates.  The trials are generated with ligament damping
c_d = 0.002 s switched on (the specimen declares none) plus noise of 0.5 deg / 0.3 mm;
the 20 deg half is fitted, the 40 deg half held out.  Nine candidates compete, among them
contact friction (which also dissipates) and a time lag (which also shifts transients).
"""
from concurrent.futures import ProcessPoolExecutor

import numpy as np
import pytest

from kneeprep.loop.diagnose import LoopSettings, Trial, diagnose
from kneeprep.loop.effects import REGISTRY
from kneeprep.loop.run import CaseSimulator
from kneeprep.loop.synthetic import drawer_pulse_case, synthetic_trial

pytestmark = pytest.mark.slow

CANDIDATES = (["reference_strain_offset:" + s for s in ("ACLam", "ACLpl", "PCLal", "MCL")]
              + ["ligament_damping", "contact_stiffness_scale", "contact_friction", "frame_offset", "time_lag"])


def _cands():
    out = []
    for c in CANDIDATES:
        name, _, target = c.partition(":")
        out.append(REGISTRY[name].with_target(target) if target else REGISTRY[name])
    return out


@pytest.fixture(scope="module")
def drawer():
    from kneeprep.model.assemble import build_lenhart2015_model
    base = build_lenhart2015_model(patella=False)
    model, starts = drawer_pulse_case(base, [20.0, 40.0], limb_mass=3.5e-3, rise=0.02, dwell=0.1,
                                      output_interval=0.002)
    return model, starts


def test_drawer_protocol_shows_damping_above_the_noise(drawer):
    """The protocol is only useful if damping moves the kinematics well beyond the noise and
    the undamped model still runs (the null of the candidate)."""
    model, _ = drawer
    sim = CaseSimulator({"d": model}, {"x": "d"}, "right")
    a = sim([])["x"]
    b = sim([(REGISTRY["ligament_damping"], np.array([0.002]))])["x"]
    rms = {d: float(np.sqrt(np.mean((a[d] - b[d]) ** 2))) for d in ("tf_external_deg", "tf_anterior_mm")}
    assert rms["tf_external_deg"] > 4 * 0.5 and rms["tf_anterior_mm"] > 3 * 0.3, rms
    # the quasi-static start (settle, flexion to 20 deg) is not where damping acts
    early = a["time_s"] < 0.1
    assert np.max(np.abs(a["tf_anterior_mm"][early] - b["tf_anterior_mm"][early])) < 0.1


def test_loop_finds_hidden_ligament_damping(drawer):
    model, starts = drawer
    hidden = 0.002
    sim = CaseSimulator({"d": model}, {"fit": "d", "holdout": "d"}, "right")
    one = lambda m: CaseSimulator({"d": m}, {"x": "d"}, "right")([])["x"]
    meas = synthetic_trial(one, model, [(REGISTRY["ligament_damping"], np.array([hidden]))], seed=3)
    t_end = float(meas["time_s"][-1])
    trials = [Trial("fit", meas, "fit", window=(0.0, starts[1])),
              Trial("holdout", meas, "holdout", window=(starts[1], t_end))]
    with ProcessPoolExecutor(2) as pool:
        rep = diagnose(sim, trials, _cands(), LoopSettings(top_k=2, max_nfev=20), map_fn=pool.map)
    ranked = rep["rounds"][0]["candidates"]
    assert ranked[0]["effect"] == "ligament_damping", [(c["effect"], c["target"]) for c in ranked]
    assert [e["name"] for e in rep["effects_added"]] == ["ligament_damping"], rep["effects_added"]
    got = rep["effects_added"][0]["params"]["c_d"]
    assert abs(got - hidden) <= 0.0003, got          # 15 % of the hidden value
    for dof in ("tf_external_deg", "tf_anterior_mm", "tf_lateral_mm"):
        b = rep["before"]["holdout"]["dofs"][dof]["rms"]
        a = rep["after"]["holdout"]["dofs"][dof]["rms"]
        assert a <= 0.4 * b, (dof, b, a)

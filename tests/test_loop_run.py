"""`run_loop` end to end on the lenhart2015 tibiofemoral model: measured trials as
results-contract CSV files, the checks, the diagnosis (output-kind candidates only, so one
solver run), loop_report.json with the contract keys, the overlay and the HTML report."""
import json

import numpy as np
import pytest

from kneeprep.loop.effects import REGISTRY
from kneeprep.loop.run import CaseSimulator, run_loop
from kneeprep.loop.synthetic import synthetic_trial
from kneeprep.post.tables import write_csv

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def ap_model():
    from kneeprep.model.assemble import build_lenhart2015_model
    from kneeprep.model.loads import make_case
    from kneeprep.model.params import LaxityCase
    case = LaxityCase(name="ap", dof="ap", flexion_deg=[20.0], settle=0.1, flex_time=0.2, hold_time=0.05,
                      ramp_time=0.2)
    return make_case(build_lenhart2015_model(patella=False), case)


def test_run_loop_writes_the_report_and_finds_a_frame_offset(ap_model, tmp_path):
    one = lambda m: CaseSimulator({"ap": m}, {"x": "ap"}, "right")([])["x"]
    off = np.zeros(6)
    off[4] = 1.5                                   # 1.5 mm anterior offset of the measured frame
    eff = REGISTRY["frame_offset"]
    paths = []
    for seed, role in ((1, "fit"), (2, "holdout")):
        tab = synthetic_trial(one, ap_model, [(eff, off)], seed=seed)
        p = write_csv(tmp_path / f"{role}.csv", tab)
        paths.append({"path": str(p), "role": role, "case": "ap"})
    rep = run_loop({"ap": ap_model}, paths, "right", tmp_path / "loop",
                   candidate_effects=[REGISTRY["frame_offset"], REGISTRY["time_lag"]], workers=1,
                   progress=lambda s: None)
    assert rep["n_simulations"] == 1                # the base run is shared by checks and diagnosis
    assert [e["name"] for e in rep["effects_added"]] == ["frame_offset"]
    assert abs(rep["effects_added"][0]["params"]["d_tf_anterior_mm"] - 1.5) < 0.1
    data = json.loads((tmp_path / "loop" / "loop_report.json").read_text())
    for key in ("trials", "candidates", "effects_added", "overlay", "seconds"):
        assert key in data
    ant = data["trials"]["holdout.csv"]["dofs"]["tf_anterior_mm"]
    assert data["trials"]["holdout.csv"]["role"] == "holdout"
    assert ant["after"]["rms"] <= 0.4 * ant["before"]["rms"]
    assert (tmp_path / "loop" / "report.html").exists()

"""Experiments: sweep condition lists, envelope arithmetic, the literature pairing, and short real
runs of the lenhart2015 tibiofemoral model (laxity ordering, PCL-sweep monotonicity)."""
import argparse
import csv
import json

import numpy as np
import pytest

from kneeprep.errors import KneeprepError
from kneeprep.experiments import cli as ecli
from kneeprep.experiments.laxity import compare_literature, envelope, run_laxity
from kneeprep.experiments.runner import drop_patella, load_base_model
from kneeprep.experiments.sweeps import (HAMSTRING_VALUES, PCL_VALUES, SwingPhaseCase, run_gait_sweeps,
                                         sweep_conditions, sweep_effects, sweep_value, window_means)
from kneeprep.model.conditions import apply_condition, expand_conditions


@pytest.fixture(scope="module")
def tf_model():
    return load_base_model("lenhart2015", patella=False)


def test_pcl_sweep_expansion_scales_pcl_only(tf_model):
    conds = expand_conditions(sweep_conditions("pcl"))
    assert [c.name for c in conds] == ["pcl_residual_1", "pcl_residual_0.9", "pcl_residual_0.8", "pcl_residual_0.7",
                                       "pcl_residual_0.6", "pcl_residual_0.5", "pcl_residual_0.4", "pcl_residual_0.3",
                                       "pcl_residual_0.2", "pcl_residual_0.15"]
    assert [sweep_value(c) for c in conds] == list(PCL_VALUES)
    k0 = {s.name: (s.structure, s.stiffness) for s in tf_model.springs}
    for c in (conds[0], conds[5], conds[-1]):
        m = apply_condition(tf_model, c)
        v = sweep_value(c)
        for s in m.springs:
            want = k0[s.name][1] * (v if s.structure in ("PCLal", "PCLpm") else 1.0)
            assert s.stiffness == pytest.approx(want, rel=1e-12), (c.name, s.name)
    assert any(s.structure == "PCLpm" for s in tf_model.springs)


def test_hamstring_sweep_expansion_and_load(tf_model):
    conds = expand_conditions(sweep_conditions("hamstrings"))
    assert [c.name for c in conds] == [f"pcl15_hamstrings_{v:g}" for v in HAMSTRING_VALUES]
    pcl0 = sum(s.stiffness for s in tf_model.springs if s.structure.startswith("PCL"))
    case = SwingPhaseCase()
    for c, v in zip(conds, HAMSTRING_VALUES):
        m = apply_condition(tf_model, c)
        assert sum(s.stiffness for s in m.springs if s.structure.startswith("PCL")) == pytest.approx(0.15 * pcl0)
        mc = case.build(m, "right")
        ham = [ld for ld in mc.loads if ld.name == "hamstrings"]
        assert len(ham) == 1 and ham[0].magnitude == pytest.approx(v)
        # the window of the study (76-100 %) lies inside the simulated part of the cycle
        t_end = mc.total_time()
        assert case.percent(t_end) == pytest.approx(100.0)
    acl = expand_conditions(sweep_conditions("acl"))
    assert [c.name for c in acl] == ["intact", "acl_deficient"]
    assert not any(s.structure.startswith("ACL") for s in apply_condition(tf_model, acl[1]).springs)
    with pytest.raises(KneeprepError):
        sweep_conditions("mcl")


def test_cli_conditions_and_parsing(capsys):
    p = argparse.ArgumentParser()
    sub = p.add_subparsers(dest="cmd")
    ecli.add_parsers(sub)
    args = p.parse_args(["experiment", "conditions", "pcl"])
    assert ecli.run(args) == 0
    out = capsys.readouterr().out
    assert "pcl_residual_0.15" in out and "pcl_residual_0.9" in out and "sweep_values" in out
    cs = ecli.parse_conditions("intact,acl_deficient,pcl_residual=0.3,hamstrings=0.8")
    assert [c.name for c in cs] == ["intact", "acl_deficient", "pcl_residual_0.3", "hamstrings_0.8"]
    for bad in ("acl", "pcl_residual=x", "intact=0.5", ""):
        with pytest.raises(KneeprepError):
            ecli.parse_conditions(bad)


def test_base_changes_parse_and_apply(tf_model):
    ch = ecli.parse_changes("remove:POL, remove:PFL1,scale:LCL=0.5")
    assert [(c.action, c.target, c.factor) for c in ch] == [("remove", "POL", 1.0), ("remove", "PFL1", 1.0),
                                                            ("scale", "LCL", 0.5)]
    m = ecli.apply_base_changes(tf_model, ch)
    n_pol = sum(s.structure == "POL" for s in tf_model.springs)
    assert n_pol > 0 and not any(s.structure == "POL" for s in m.springs)
    assert [s.name for s in m.springs if s.structure == "PFL"] == [
        s.name for s in tf_model.springs if s.structure == "PFL" and s.name != "PFL1"]
    k0 = {s.name: s.stiffness for s in tf_model.springs}
    for s in m.springs:
        assert s.stiffness == (0.5 * k0[s.name] if s.structure == "LCL" else k0[s.name])
    assert m.meta["base_changes"] == "remove:POL,remove:PFL1,scale:LCL=0.5" and "condition" not in m.meta
    assert len(tf_model.springs) == len(m.springs) + n_pol + 1       # the base itself is untouched
    assert ecli.apply_base_changes(tf_model, []) is tf_model
    for bad in ("drop:POL", "remove:", "scale:LCL", "scale:LCL=x", "scale:LCL=-1"):
        with pytest.raises(KneeprepError, match="base change"):
            ecli.parse_changes(bad)
    with pytest.raises(KneeprepError, match="unknown target 'XYZ'"):
        ecli.apply_base_changes(tf_model, ecli.parse_changes("remove:XYZ"))


def _synthetic_laxity(compliance, offset, angles=(0.0, 30.0), peak=80.0):
    """Flexion held at each angle; load 0 -> +peak -> -peak -> 0; displacement = offset + c * load."""
    f, load = [], []
    s = np.linspace(0, 1, 11)   # first loaded frame at 10 % of the peak (above the 5 % unloaded limit)
    for a in angles:
        seg = np.concatenate([np.zeros(5), peak * s, peak * (1 - 2 * s), -peak * (1 - s)])
        load += list(seg)
        f += [a] * len(seg)
    load = np.array(load)
    f = np.array(f)
    disp = np.array([offset[a] for a in f]) + compliance * load
    return {"time_s": np.arange(len(f)) * 0.01, "tf_flexion_deg": f, "applied_anterior_N": load, "tf_anterior_mm": disp}


def test_envelope_relative_columns_analytic():
    off = {0.0: 1.5, 30.0: 4.0}
    env = envelope(_synthetic_laxity(0.05, off), "ap", flexion_deg=[0, 30])
    np.testing.assert_allclose(env["flexion_deg"], [0, 30])
    np.testing.assert_allclose(env["disp_zero"], [1.5, 4.0])
    np.testing.assert_allclose(env["rel_pos"], [4.0, 4.0], atol=1e-9)     # 0.05 mm/N x 80 N
    np.testing.assert_allclose(env["rel_neg"], [-4.0, -4.0], atol=1e-9)
    np.testing.assert_allclose(env["total"], [8.0, 8.0], atol=1e-9)
    with pytest.raises(KneeprepError, match="60"):
        envelope(_synthetic_laxity(0.05, off), "ap", flexion_deg=[0, 60])


def test_literature_pairing():
    e_int = {"condition": "intact", "dof": "ap", "flexion_deg": np.array([0.0, 30.0, 90.0]),
             "total": np.array([5.0, 7.0, 6.0]), "rel_pos": np.array([2.0, 3.0, 2.5]),
             "rel_neg": np.array([-3.0, -4.0, -3.5])}
    e_acl = dict(e_int, condition="acl_deficient", total=np.array([9.0, 15.0, 8.0]))
    rows = compare_literature([e_int, e_acl])
    by = {(r["kind"], r["lit_flexion_deg"]): r for r in rows if r["dof"] == "ap"}
    assert by[("total", 0.0)]["model_value"] == 5.0 and by[("total", 0.0)]["lit_value"] == 3.7
    assert by[("total", 20.0)]["model_flexion_deg"] == 30.0 and by[("total", 20.0)]["model_value"] == 7.0
    assert by[("anterior", 30.0)]["model_value"] == 3.0            # KT-1000 drawer vs rel_pos
    assert by[("acl_increase", 90.0)]["model_value"] == pytest.approx(2.0)
    assert by[("acl_increase", 20.0)]["model_value"] == pytest.approx(8.0)
    vv = [r for r in rows if r["dof"] == "vv"]
    assert vv and all(r["model_value"] is None for r in vv)        # no vv envelope given


def test_drop_patella():
    full = load_base_model("lenhart2015", patella=True)
    tf = drop_patella(full)
    assert "patella" in [b.name for b in full.bodies] and "patella" not in [b.name for b in tf.bodies]
    assert all("patella" not in (s.a.body, s.b.body) for s in tf.springs)
    assert all("patella" not in (c.master[0], c.slave[0]) for c in tf.contacts)
    assert len(tf.springs) < len(full.springs)
    with pytest.raises(KneeprepError):
        load_base_model("no_such_source.txt")


@pytest.mark.slow
def test_ap_laxity_acl_ordering_real_run(tf_model, tmp_path):
    """Anterior drawer at 30 deg, shortened timing: the ACL-deficient tibia goes further anterior
    under +80 N than the intact one, and +load / -load move the tibia to opposite sides of its
    unloaded pose."""
    timing = {"settle": 0.1, "flex_time": 0.2, "hold_time": 0.05, "ramp_time": 0.2}
    s = run_laxity(tf_model, tmp_path, dofs=("ap",), flexion_deg=(30.0,), timing=timing)
    env = {e["condition"]: e for e in s["envelopes"]}
    for name, e in env.items():
        assert e["complete"], name
        assert e["rel_pos"][0] > 0 > e["rel_neg"][0], (name, e["rel_pos"], e["rel_neg"])
        assert e["load_pos"][0] == pytest.approx(80.0, rel=0.02) and e["load_neg"][0] == pytest.approx(-80.0, rel=0.02)
    assert env["acl_deficient"]["disp_pos"][0] > env["intact"]["disp_pos"][0]
    # the CSV holds the summary's numbers
    with open(tmp_path / "laxity_envelopes.csv") as fh:
        rows = {r["condition"]: r for r in csv.DictReader(fh)}
    for name, e in env.items():
        assert float(rows[name]["disp_pos"]) == e["disp_pos"][0]
    assert (tmp_path / "laxity_envelopes.png").stat().st_size > 10_000
    assert json.loads((tmp_path / "laxity_summary.json").read_text())["loads"]["ap"] == 80.0


@pytest.mark.slow
def test_pcl_sweep_monotone_and_hamstrings_reduce(tf_model, tmp_path):
    """Hamstring-loaded end of swing: less PCL stiffness -> the tibia sits more posteriorly;
    less hamstring force at PCL 15 % -> less posterior."""
    s = run_gait_sweeps(tf_model, tmp_path, pcl_values=(1.0, 0.5, 0.15), hamstring_values=(1.0, 0.6))
    assert s["complete"]
    post = {r["value"]: r["posterior_change_mm"] for r in s["pcl"]}
    assert post[1.0] == 0.0
    assert post[0.15] > post[0.5] > post[1.0]
    red = {r["value"]: r["posterior_reduction_mm"] for r in s["hamstrings"]}
    assert red[0.6] > 0.0
    # PCL force falls with its stiffness
    pcl_n = {r["value"]: r["pcl_N"] for r in s["pcl"]}
    assert pcl_n[0.15] < pcl_n[1.0]
    assert (tmp_path / "gait_sweeps.png").is_file() and (tmp_path / "pcl_sweep.csv").is_file()
    # force budget of PCL 100 % and 15 %: the tibia's forces balance (residual = inertia + drag,
    # small against the hamstrings' posterior pull) and the PCL's anterior push falls with it
    b = s["force_budget"]
    assert set(b) == {"pcl_residual_1", "pcl_residual_0.15"}
    for c in b.values():
        assert c["complete"]
        assert c["sources"]["load:hamstrings"]["anterior_N"] < 0
        assert abs(c["sources"]["residual"]["anterior_N"]) < 0.1 * abs(c["sources"]["load:hamstrings"]["anterior_N"])
    push = {k: v["sources"]["lig:PCLal"]["anterior_N"] + v["sources"]["lig:PCLpm"]["anterior_N"] for k, v in b.items()}
    assert push["pcl_residual_0.15"] < push["pcl_residual_1"]
    assert (tmp_path / "force_budget.csv").is_file() and (tmp_path / "gait_sweeps_budget.png").is_file()
    # the PCL alone carrying a pull: a weaker PCL needs more posterior shift for the same pull
    alone = {(r["pull"], r["fraction"]): r["increase_mm"] for r in s["pcl_alone"]}
    for P in ("intact", 50.0, 150.0):
        assert alone[(P, 0.15)] > alone[(P, 0.5)] > 0.0, P
    assert alone[("intact", 0.15)] < alone[(150.0, 0.15)]      # the intact PCL carries far less than 150 N here
    assert (tmp_path / "pcl_alone.csv").is_file()


def test_window_means_needs_frames():
    t = {"tf_anterior_mm": np.zeros(5), "time_s": np.arange(5.0)}
    with pytest.raises(KneeprepError, match="window"):
        window_means(t, np.array([0.0, 10, 20, 30, 40]))


def test_window_means_flag_subluxation():
    pct = np.linspace(0.0, 100.0, 11)
    t = {"tf_anterior_mm": -np.arange(11.0), "tf_superior_mm": np.full(11, -30.0) + np.r_[0.0, np.full(10, 1.0)],
         "tf_medial_contact_N": np.full(11, 100.0), "tf_lateral_contact_N": np.full(11, 50.0)}
    m = window_means(t, pct, (75.0, 100.0))           # frames at 80, 90, 100 %
    assert m["frames"] == 3 and m["tf_anterior_mm"] == pytest.approx(-9.0) and m["tf_contact_N"] == 150.0
    assert m["max_separation_mm"] == 1.0 and m["subluxed"] is False
    t["tf_superior_mm"][3] = -54.0                     # the joint came apart outside the window too
    m = window_means(t, pct, (75.0, 100.0))
    assert m["max_separation_mm"] == 24.0 and m["subluxed"] is True
    t["tf_superior_mm"][3] = -20.1                     # origins 30 mm apart: separation is from frame 0
    ok = window_means(t, pct, (75.0, 100.0))
    assert ok["subluxed"] is False
    rows = {r["condition"]: r for r in sweep_effects({"ref": m, "b": ok}, {"ref": 1.0, "b": 0.5}, "ref")}
    assert rows["b"]["reference_subluxed"] and rows["ref"]["subluxed"] and not rows["b"]["subluxed"]
    assert not sweep_effects({"ref": ok, "b": m}, {"ref": 1.0, "b": 0.5}, "ref")[1]["reference_subluxed"]


def test_tibial_force_budget_components_and_frames():
    """The force budget of the tibia (kneeprep.experiments.budget) on hand-made results: a femur at
    rest, a tibia turned 30 deg about z and shifted in frame 1; each source's force on the tibia,
    resolved in the tibial anatomical frame, equals the vector worked out by hand, and the
    residual is minus their sum."""
    from kneeprep.experiments.budget import tibial_force_budget, window_budget
    from kneeprep.model.model import ContactPair, Endpoint, Load, Model, RigidBody, Spring
    from kneeprep.model.results import Results

    def body(name):
        return RigidBody(name, mass=1e-3, com=np.zeros(3), inertia=np.eye(3))

    pf, pt, pp = np.array([0.0, 40.0, 0.0]), np.array([10.0, -5.0, 0.0]), np.array([30.0, 20.0, 0.0])
    model = Model("budget", bodies=[body("femur"), body("tibia"), body("patella")],
                  springs=[Spring("acl1", "ACLx", "blankevoort", Endpoint("tibia", pt), Endpoint("femur", pf), 1.0, 1.0),
                           Spring("pt1", "PT", "blankevoort", Endpoint("patella", pp), Endpoint("tibia", pt), 1.0, 1.0)],
                  contacts=[ContactPair("tf_medial", ("femur", "fc"), ("tibia", "medial_tc")),
                            ContactPair("tf_lateral", ("tibia", "lateral_tc"), ("femur", "fc"))],
                  loads=[Load("ham", "force", "tibia", vector=np.array([0.0, 0.6, -0.8]), point=pt, frame="femur")])
    a = np.radians(30.0)
    R = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    poses = np.tile(np.eye(4), (2, 3, 1, 1))
    poses[1, 1, :3, :3] = R
    poses[1, 1, :3, 3] = [2.0, -3.0, 1.0]
    cf = np.zeros((2, 2, 3))
    cf[:, 0] = [1.0, -200.0, 5.0]           # on the slave (tibia): femur on tibia as is
    cf[:, 1] = [4.0, 150.0, 0.0]            # on the slave (femur): the tibia gets minus this
    reac = np.array([[3.0, 1.0, 0.0], [-7.0, 2.0, 1.0]])
    res = Results(time=np.array([0.0, 0.1]), step=np.zeros(2, int), step_names=["s"],
                  body_names=["femur", "tibia", "patella"], body_poses=poses, spring_names=["acl1", "pt1"],
                  spring_structures=["ACLx", "PT"], spring_forces=np.array([[100.0, 40.0], [80.0, 60.0]]),
                  contact_names=["tf_medial", "tf_lateral"], contact_force=cf, contact_cop=np.zeros((2, 2, 3)),
                  load_names=["ham"], load_values=np.array([[50.0], [70.0]]))
    b = tibial_force_budget(model, res, {"ankle": reac})
    assert set(b) == {"lig:ACLx", "tendon:PT", "contact:medial", "contact:lateral", "load:ham", "joint:ankle", "residual"}
    for i, Rt in enumerate((np.eye(3), R)):
        t_pt = Rt @ pt + poses[i, 1, :3, 3]
        want = {"lig:ACLx": res.spring_forces[i, 0] * (pf - t_pt) / np.linalg.norm(pf - t_pt),
                "tendon:PT": res.spring_forces[i, 1] * (pp - t_pt) / np.linalg.norm(pp - t_pt),
                "contact:medial": cf[i, 0], "contact:lateral": -cf[i, 1],
                "load:ham": res.load_values[i, 0] * np.array([0.0, 0.6, -0.8]), "joint:ankle": reac[i]}
        total = np.zeros(3)
        for k, F in want.items():
            loc = Rt.T @ F                   # tibial anatomical frame = the tibia's pose (identity frame)
            assert b[k]["anterior_N"][i] == pytest.approx(loc[0], abs=1e-9), (k, i)
            assert b[k]["superior_N"][i] == pytest.approx(loc[1], abs=1e-9), (k, i)
            assert b[k]["magnitude_N"][i] == pytest.approx(np.linalg.norm(F), abs=1e-9)
            total += F
        assert b["residual"]["anterior_N"][i] == pytest.approx(-(Rt.T @ total)[0], abs=1e-9)
    w = window_budget(b, np.array([False, True]))
    assert w["load:ham"]["anterior_N"] == b["load:ham"]["anterior_N"][1]
    with pytest.raises(ValueError, match="reaction"):
        tibial_force_budget(model, res, {"ankle": reac[:1]})


def test_posterior_support_curve_by_hand():
    """posterior_support_curve on hand-made poses: a femur at rest, a tibia turned 10 deg about z;
    one PCL bundle.  The tibial insertion moved by -s along the tibia's anterior axis gives a
    bundle length, a Blankevoort tension (toe k e^2 / (4 e_l) up to 2 e_l, then k (e - e_l)) and its
    anterior component on the tibia, all worked out here; the stiffness factor scales it; bundles
    of other structures take no part."""
    from kneeprep.experiments.budget import posterior_support_curve
    from kneeprep.model.model import Endpoint, Model, RigidBody, Spring
    from kneeprep.model.results import Results

    def body(name):
        return RigidBody(name, mass=1e-3, com=np.zeros(3), inertia=np.eye(3))

    pf, pt = np.array([-12.0, 30.0, 4.0]), np.array([-20.0, -5.0, 1.0])   # femoral end posterior-superior
    L_ref = np.linalg.norm(pf - pt)
    k, e_l, L0 = 900.0, 0.03, L_ref / 1.01
    model = Model("pcl", bodies=[body("femur"), body("tibia")],
                  springs=[Spring("pcl1", "PCLal", "blankevoort", Endpoint("tibia", pt), Endpoint("femur", pf), k, L0,
                                  linear_strain=e_l),
                           Spring("lcl1", "LCL", "blankevoort", Endpoint("femur", pf), Endpoint("tibia", -pt), 1e4, 1.0)])
    a = np.radians(10.0)
    R = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    poses = np.tile(np.eye(4), (2, 2, 1, 1))
    poses[1, 1, :3, :3] = R
    poses[1, 1, :3, 3] = [0.3, 0.2, 0.1]
    res = Results(time=np.array([0.0, 0.1]), step=np.zeros(2, int), step_names=["s"], body_names=["femur", "tibia"],
                  body_poses=poses, spring_names=["pcl1", "lcl1"], spring_structures=["PCLal", "LCL"],
                  spring_forces=np.zeros((2, 2)))
    shifts = np.array([0.0, 0.5, 2.0, 6.0])
    got = posterior_support_curve(model, res, [0, 1], shifts)
    for i, (Rt, t) in enumerate(((np.eye(3), np.zeros(3)), (R, poses[1, 1, :3, 3]))):
        ant = Rt[:, 0]                                   # tibial anterior axis (identity anatomical frame)
        for j, sft in enumerate(shifts):
            d = pf - (Rt @ pt + t - sft * ant)
            e = np.linalg.norm(d) / L0 - 1.0
            F = 0.0 if e <= 0 else (k * e * e / (4 * e_l) if e <= 2 * e_l else k * (e - e_l))
            assert got[i, j] == pytest.approx(F * d @ ant / np.linalg.norm(d), rel=1e-12, abs=1e-12), (i, j)
    assert got[0, -1] > got[0, 0] > 0                    # moving the tibia back stretches the bundle
    assert np.allclose(posterior_support_curve(model, res, [0, 1], shifts, factor=0.15), 0.15 * got, rtol=1e-12)
    with pytest.raises(ValueError, match="no femur-tibia bundles"):
        posterior_support_curve(model, res, [0], shifts, structures=("ACLam",))
    # pcl_alone_rows: the shift where the weakened bundle pushes back with P, minus the intact one's,
    # found here by root finding on the hand formula
    from scipy.optimize import brentq

    from kneeprep.experiments.budget import pcl_alone_rows

    def push(i, sft, fac):
        Rt, t = ((np.eye(3), np.zeros(3)), (R, poses[1, 1, :3, 3]))[i]
        d = pf - (Rt @ pt + t - sft * Rt[:, 0])
        e = np.linalg.norm(d) / L0 - 1.0
        F = 0.0 if e <= 0 else (k * e * e / (4 * e_l) if e <= 2 * e_l else k * (e - e_l))
        return fac * F * d @ Rt[:, 0] / np.linalg.norm(d)

    def first_shift(i, fac, P):          # first shift at which the bundle pushes back with P
        return 0.0 if push(i, 0.0, fac) >= P else brentq(lambda x: push(i, x, fac) - P, 0.0, 40.0)

    rows = pcl_alone_rows(model, res, [True, True], [0.5, 0.15], pulls=(20.0,), structures=("PCLal",))
    assert [(r["pull"], r["fraction"]) for r in rows] == [("intact", 0.5), (20.0, 0.5), ("intact", 0.15), (20.0, 0.15)]
    for r in rows:
        inc = []
        for i in (0, 1):
            P = push(i, 0.0, 1.0) if r["pull"] == "intact" else r["pull"]
            inc.append(first_shift(i, r["fraction"], P) - first_shift(i, 1.0, P))
        assert r["increase_mm"] == pytest.approx(np.mean(inc), abs=2e-3), r     # 0.05 mm samples, linear between
    assert rows[3]["increase_mm"] > rows[1]["increase_mm"] > 0


def test_study_budget_rows():
    """The study comparison lists each budget source of at least 1 N, most posterior first."""
    from kneeprep.experiments.study import COMPARISON_HEADER, budget_rows
    sw = {"window_percent": [76.0, 100.0], "force_budget": {"pcl_residual_1": {"complete": True, "sources": {
        "load:hamstrings": {"anterior_N": -58.0, "superior_N": 150.0, "magnitude_N": 160.0},
        "lig:PCLal": {"anterior_N": 20.0, "superior_N": 30.0, "magnitude_N": 36.0},
        "lig:LCL": {"anterior_N": 0.4, "superior_N": 7.0, "magnitude_N": 7.0}}}}}
    rows = budget_rows(sw)
    assert [r[0].split(": ")[-1] for r in rows] == ["load:hamstrings", "lig:PCLal"]
    assert rows[0][1:5] == ["pcl_residual_1", -58.0, None, "N"] and len(rows[0]) == len(COMPARISON_HEADER)
    assert budget_rows({"pcl": []}) == []


def test_study_rows_from_a_reused_sweep(tmp_path):
    """run_study with reuse reads the sweep summary and lists the sweep rows (subluxed ones say so)
    and the PCL-alone rows beside the study's figures."""
    from kneeprep.experiments.study import run_study
    sw = {"window_percent": [76.0, 100.0], "force_budget": None,
          "pcl": [{"condition": "pcl_residual_1", "value": 1.0, "posterior_change_mm": 0.0, "contact_change_N": 0.0,
                   "study_posterior_change_mm": None, "study_contact_change_N": None},
                  {"condition": "pcl_residual_0.15", "value": 0.15, "posterior_change_mm": 6.4, "contact_change_N": -190.0,
                   "study_posterior_change_mm": 10.0, "study_contact_change_N": 500.0, "subluxed": True,
                   "max_separation_mm": 49.0}],
          "hamstrings": [],
          "pcl_alone": [{"pull": "intact", "pull_mean_N": 14.6, "fraction": 0.15, "increase_mm": 2.35},
                        {"pull": 50.0, "pull_mean_N": 50.0, "fraction": 0.15, "increase_mm": 4.45},
                        {"pull": 150.0, "pull_mean_N": 150.0, "fraction": 0.15, "increase_mm": 8.95}]}
    (tmp_path / "gait_sweeps").mkdir()
    (tmp_path / "gait_sweeps" / "gait_sweeps_summary.json").write_text(json.dumps(sw))
    s = run_study(None, tmp_path, laxity=False, peer=False, reuse=True)
    rows = s["comparison"]
    sub = [r for r in rows if r["condition"] == "pcl_residual_0.15" and r["figure"].startswith("posterior tibial")]
    assert len(sub) == 1 and sub[0]["kneeprep"] == 6.4 and "SUBLUXED (tibia 49 mm" in sub[0]["note"]
    alone = [r for r in rows if "PCL alone" in r["figure"]]
    assert [(r["kneeprep"], r["study"]) for r in alone] == [(2.35, 10.0), (8.95, 10.0)]
    assert "its intact load" in alone[0]["figure"] and "150 N" in alone[1]["figure"]
    assert (tmp_path / "study_comparison.csv").is_file()


def test_swing_tone_targets_taper():
    from kneeprep.experiments.gait import swing_tone_targets
    pct = np.arange(60.0, 101.0, 2.0)
    q = np.where(pct < 72, 640.0, 300.0)
    flat = swing_tone_targets(pct, (72.0, 94.0), 10.0, 0.0, q)
    assert np.all(flat == 10.0)
    t = swing_tone_targets(pct, (72.0, 94.0), 10.0, 6.0, q)
    want = {72.0: 640.0, 74.0: 10 + 630 * 2 / 3, 76.0: 10 + 630 / 3, 78.0: 10.0, 90.0: 10.0}
    for p_, v in want.items():
        assert t[pct == p_][0] == pytest.approx(v)
    # a quadriceps already below its tone at the window's start: no taper above the tone
    assert np.all(swing_tone_targets(pct, (72.0, 94.0), 10.0, 6.0, np.full(len(pct), 3.0)) == 10.0)
    # no row before the window: the plain tone
    assert np.all(swing_tone_targets(pct, (50.0, 94.0), 10.0, 6.0, q) == 10.0)


def test_sweep_survives_a_condition_whose_case_fails(tf_model, tmp_path):
    """A condition whose case cannot be built (e.g. a calibration run that stopped) is recorded as
    failed, with no tables; the other conditions of the sweep still run and are reported."""
    from kneeprep.errors import SolverError

    class Failing(SwingPhaseCase):
        def build(self, model, side):
            if model.meta.get("condition") == "pcl_residual_0.5":
                raise SolverError("step 'gait', t = 1.16 s: runaway energy (test)")
            return super().build(model, side)

    s = run_gait_sweeps(tf_model, tmp_path, pcl_values=(1.0, 0.5, 0.15), hamstring_values=(), case=Failing(),
                        budget=False)
    assert not s["complete"]
    rows = {r["condition"]: r for r in s["pcl"]}
    assert rows["pcl_residual_0.5"]["failed"] and np.isnan(rows["pcl_residual_0.5"]["posterior_change_mm"])
    assert not rows["pcl_residual_0.15"]["failed"] and rows["pcl_residual_0.15"]["posterior_change_mm"] > 0
    info = json.loads((tmp_path / "pcl_residual_0.5" / "swing" / "run.json").read_text())
    assert info["kinematics"] is None and "runaway energy (test)" in info["message"] and not info["complete"]
    assert (tmp_path / "gait_sweeps.png").is_file()
    with pytest.raises(KneeprepError, match="no kinematics table"):
        from kneeprep.experiments.runner import read_table
        read_table(info)

"""Conditions: presets, targets by structure / spring / load / hex body / contact, sweeps, errors."""
import numpy as np
import pytest

from kneeprep.errors import KneeprepError
from kneeprep.model.conditions import apply_condition, expand_conditions
from kneeprep.model.model import Endpoint, Load, Model, RigidBody, Spring, ContactPair
from kneeprep.model.params import ConditionChange, ConditionParams


def _model():
    bodies = [RigidBody("femur", 1e-3, np.zeros(3), np.eye(3)), RigidBody("tibia", 1e-3, np.zeros(3), np.eye(3))]
    springs = []
    for st, k in (("ACLam", 820.0), ("ACLpl", 820.0), ("PCLal", 900.0), ("PCLpm", 300.0), ("LCL", 600.0)):
        for i in range(2):
            springs.append(Spring(f"{st}{i + 1}", st, "blankevoort", Endpoint("femur", np.zeros(3)),
                                  Endpoint("tibia", np.array([0, -30.0, 0])), k, 28.0))
    loads = [Load("hamstrings_medial", "force", "tibia", vector=np.array([0, 1.0, 0]), magnitude=100.0),
             Load("hamstrings_lateral", "force", "tibia", vector=np.array([0, 1.0, 0]), magnitude=80.0),
             Load("knee_flexion", "prescribed_rotation", "tibia", relative_to="femur")]
    contacts = [ContactPair("tf_medial", ("femur", "fc"), ("tibia", "mtc"), "linear", {"stiffness": 5.0})]
    return Model("m", bodies=bodies, springs=springs, loads=loads, contacts=contacts)


def test_intact_and_acl_deficient():
    m = _model()
    intact = apply_condition(m, ConditionParams(name="intact"))
    assert len(intact.springs) == len(m.springs) and intact.meta["condition"] == "intact"
    acld = apply_condition(m, ConditionParams(name="acld", preset="acl_deficient"))
    assert {s.structure for s in acld.springs} == {"PCLal", "PCLpm", "LCL"}
    assert len(m.springs) == 10  # the base model is untouched


def test_pcl_residual_sweep_and_hamstrings():
    m = _model()
    conds = expand_conditions([ConditionParams(name="pcl", preset="pcl_residual",
                                               sweep_values=[0.9, 0.5, 0.15])])
    assert [c.name for c in conds] == ["pcl_0.9", "pcl_0.5", "pcl_0.15"]
    mods = [apply_condition(m, c) for c in conds]
    for c, mm in zip((0.9, 0.5, 0.15), mods):
        ks = {s.name: s.stiffness for s in mm.springs}
        assert ks["PCLal1"] == pytest.approx(900.0 * c) and ks["PCLpm2"] == pytest.approx(300.0 * c)
        assert ks["ACLam1"] == 820.0
    h = apply_condition(m, ConditionParams(name="h60", preset="pcl_residual", value=0.15,
                                           changes=[ConditionChange(target="hamstrings", factor=0.6)]))
    mags = {ld.name: ld.magnitude for ld in h.loads}
    assert mags["hamstrings_medial"] == pytest.approx(60.0) and mags["hamstrings_lateral"] == pytest.approx(48.0)


def test_targets_by_name_and_sweep_target():
    m = _model()
    out = apply_condition(m, ConditionParams(name="x", changes=[
        ConditionChange(target="LCL1", action="remove"),
        ConditionChange(target="tf_medial", action="scale", factor=2.0)]))
    assert "LCL1" not in {s.name for s in out.springs} and "LCL2" in {s.name for s in out.springs}
    assert out.contacts[0].params["stiffness"] == 10.0
    conds = expand_conditions([ConditionParams(name="lcl", sweep_target="LCL", sweep_values=[0.5, 2])])
    assert [c.name for c in conds] == ["lcl_0.5", "lcl_2"]
    assert apply_condition(m, conds[1]).springs[-1].stiffness == 1200.0


def test_unknown_target_and_bad_conditions():
    m = _model()
    with pytest.raises(KneeprepError, match="unknown target 'ACLX'"):
        apply_condition(m, ConditionParams(name="bad", changes=[ConditionChange(target="ACLX", action="remove")]))
    with pytest.raises(KneeprepError, match="kinematic"):
        apply_condition(m, ConditionParams(name="bad", changes=[ConditionChange(target="knee_flexion", factor=2)]))
    with pytest.raises(KneeprepError, match="duplicate"):
        expand_conditions([ConditionParams(name="a"), ConditionParams(name="a")])
    with pytest.raises(KneeprepError, match="expand"):
        apply_condition(m, ConditionParams(name="s", sweep_target="LCL", sweep_values=[1.0]))
    with pytest.raises(ValueError):
        ConditionParams(name="p", preset="pcl_residual")  # needs a value

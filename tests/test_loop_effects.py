"""Model effects of the loop, checked against the model assembly they stand for."""
import numpy as np
import pytest

from kneeprep.errors import KneeprepError
from kneeprep.loop.effects import REGISTRY, apply_effects


@pytest.fixture(scope="module")
def tf_model():
    from kneeprep.model.assemble import LENHART2015_DIR, build_lenhart2015_model
    m = build_lenhart2015_model(patella=False)
    m.meta["meniscus_meshes"] = {k: str(LENHART2015_DIR / "meshes" / f"{k}.vtu")
                                 for k in ("medial_meniscus", "lateral_meniscus")}
    return m


def _horns(model):
    return np.array([s.stiffness for s in model.springs if s.structure.endswith("_horn")])


def test_menisci_effect_builds_what_the_assembly_builds(tf_model):
    from kneeprep.model.assemble import build_lenhart2015_model
    ref = build_lenhart2015_model(patella=False, menisci=True)
    eff = REGISTRY["menisci"]
    assert eff.discrete and eff.n_params == 2
    on = apply_effects(tf_model, [(eff, eff.start_values())])
    assert [h.name for h in on.hex_bodies] == [h.name for h in ref.hex_bodies]
    assert sorted(c.name for c in on.contacts) == sorted(c.name for c in ref.contacts)
    assert sorted(s.structure for s in on.springs) == sorted(s.structure for s in ref.springs)
    np.testing.assert_allclose(_horns(on), _horns(ref))
    stiff = apply_effects(tf_model, [(eff, np.array([2.0]))])
    np.testing.assert_allclose(_horns(stiff), 2.0 * _horns(on))     # horn_scale scales E of k = E A / (N L)
    assert not tf_model.hex_bodies                                   # the base model is untouched


def test_menisci_effect_refuses_a_model_with_menisci_or_without_meshes(tf_model):
    eff = REGISTRY["menisci"]
    on = apply_effects(tf_model, [(eff, np.array([1.0]))])
    with pytest.raises(KneeprepError, match="already has"):
        apply_effects(on, [(eff, np.array([1.0]))])
    bare = apply_effects(tf_model, [])
    bare.meta.pop("meniscus_meshes")
    with pytest.raises(KneeprepError, match="meniscus hex meshes"):
        apply_effects(bare, [(eff, np.array([1.0]))])


def test_reference_strain_offset_and_damping(tf_model):
    e = REGISTRY["reference_strain_offset"].with_target("ACLpl")
    m = apply_effects(tf_model, [(e, np.array([0.04]))])
    a0 = np.array([s.slack_length for s in tf_model.springs if s.structure == "ACLpl"])
    a1 = np.array([s.slack_length for s in m.springs if s.structure == "ACLpl"])
    np.testing.assert_allclose(a1, a0 / 1.04)
    d = apply_effects(tf_model, [(REGISTRY["ligament_damping"], np.array([0.003]))])
    assert {s.damping for s in d.springs if s.law == "blankevoort"} == {0.003}


def test_patellar_frame_offset_moves_only_the_patellar_columns():
    e = REGISTRY["patellar_frame_offset"]
    assert e.kind == "output" and len(e.params) == 6
    tab = {"time_s": np.arange(4.0), "pf_superior_mm": np.zeros(4), "pf_flexion_deg": np.ones(4),
           "tf_anterior_mm": np.full(4, 2.0)}
    v = np.array([1.5, 0, 0, 0, 0, -11.0])
    from kneeprep.loop.effects import apply_output_effects
    out = apply_output_effects(tab, [(e, v)])
    np.testing.assert_allclose(out["pf_superior_mm"], -11.0)
    np.testing.assert_allclose(out["pf_flexion_deg"], 2.5)
    np.testing.assert_allclose(out["tf_anterior_mm"], 2.0)
    np.testing.assert_allclose(tab["pf_superior_mm"], 0.0)     # the input table is not changed

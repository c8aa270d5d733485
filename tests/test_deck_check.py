"""check_deck: a valid deck has no problems; each deliberately broken deck is reported by name."""
import h5py
import numpy as np
import pytest

from kneeprep.formats.check import check_deck, check_model, hex_corner_jacobians
from kneeprep.formats.examples import hex_block, tiny_model
from kneeprep.formats.native import write_kdeck


@pytest.fixture
def deck(tmp_path):
    p = tmp_path / "tiny.kdeck"
    write_kdeck(tiny_model(), p)
    return p


def _problems_after(deck, edit):
    with h5py.File(deck, "r+") as f:
        edit(f)
    return check_deck(deck)


def test_valid_deck_has_no_problems(deck):
    assert check_deck(deck) == []


def _replace(f, path, data):
    del f[path]
    f[path] = data


BROKEN = {
    # name: (edit, expected substring)
    "missing array": (lambda f: f.__delitem__("springs/ACLam_1/b_point"), "springs/ACLam_1/b_point: missing array"),
    "missing group": (lambda f: f.__delitem__("steps"), "steps: missing group"),
    "missing attribute": (lambda f: f["bodies/tibia"].attrs.__delitem__("mass"), "bodies/tibia: missing attribute 'mass'"),
    "wrong shape": (lambda f: _replace(f, "hex_bodies/medial_meniscus/nodes", np.zeros((12, 2))),
                    "hex_bodies/medial_meniscus/nodes: shape (12, 2), expected (n, 3)"),
    "inconsistent dims": (lambda f: _replace(f, "hex_bodies/medial_meniscus/element_axes", np.zeros((3, 3, 3))),
                          "element_axes: shape (3, 3, 3) does not match"),
    "wrong dtype": (lambda f: _replace(f, "hex_bodies/medial_meniscus/elements",
                                       f["hex_bodies/medial_meniscus/elements"][()].astype(float)),
                    "hex_bodies/medial_meniscus/elements: dtype float64 is not integer"),
    "wrong attribute type": (lambda f: f["springs/ACLam_1"].attrs.__setitem__("stiffness", "stiff"),
                             "springs/ACLam_1: attribute 'stiffness' = 'stiff' is not float"),
    "unknown schema": (lambda f: f.attrs.__setitem__("schema_version", 7), "schema_version 7 unknown"),
    "not a deck": (lambda f: f.attrs.__setitem__("format", "other"), "expected 'kneeprep-deck'"),
    "NaN": (lambda f: f["hex_bodies/medial_meniscus/nodes"].__setitem__((3, 1), np.nan),
            "hex_bodies/medial_meniscus/nodes: 1 NaN/inf value(s), first at index [[3, 1]]"),
    "inf in point": (lambda f: f["springs/ACLam_1/a_point"].__setitem__(0, np.inf), "springs/ACLam_1/a_point: 1 NaN/inf"),
    "unknown node set": (lambda f: f["contacts/mm_tibia"].attrs.__setitem__("slave_surface", "bottm"),
                         "contacts/mm_tibia: hex body 'medial_meniscus' has no node set 'bottm'"),
    "face surface as hex slave": (lambda f: f["contacts/mm_tibia"].attrs.__setitem__("slave_surface", "top_face"),
                                  "has no node set 'top_face' (it is a face surface"),
    "unknown surface": (lambda f: f["contacts/tf_medial"].attrs.__setitem__("master_surface", "cart"),
                        "contacts/tf_medial: rigid body 'tibia' has no surface 'cart'"),
    "unknown body": (lambda f: f["springs/ACLam_1"].attrs.__setitem__("b_body", "tibio"),
                     "springs/ACLam_1/b: unknown body 'tibio'"),
    "unknown material": (lambda f: f["hex_bodies/medial_meniscus"].attrs.__setitem__("material", "menisc"),
                         "hex_bodies/medial_meniscus: unknown material 'menisc'"),
    "unknown amplitude": (lambda f: f["loads/ap_force"].attrs.__setitem__("amplitude", "rmp"),
                          "loads/ap_force: unknown amplitude 'rmp'"),
    "unknown step": (lambda f: f["loads/ap_force"].attrs.__setitem__("steps", '["lod"]'),
                     "loads/ap_force: unknown step 'lod'"),
    "unknown load body": (lambda f: f["loads/ie_torque"].attrs.__setitem__("body", "fibula"),
                          "loads/ie_torque: unknown rigid body 'fibula'"),
    "negative stiffness": (lambda f: f["springs/ACLam_1"].attrs.__setitem__("stiffness", -5.0),
                           "springs/ACLam_1: stiffness = -5.0 must be >= 0"),
    "zero mass": (lambda f: f["bodies/tibia"].attrs.__setitem__("mass", 0.0), "bodies/tibia: mass = 0.0 must be > 0"),
    "negative mass": (lambda f: f["bodies/patella"].attrs.__setitem__("mass", -1.0), "bodies/patella: mass = -1.0 must be > 0"),
    "element index out of range": (lambda f: f["hex_bodies/medial_meniscus/elements"].__setitem__((1, 6), 12),
                                   "hex_bodies/medial_meniscus/elements: 1 node index(es) out of range 0..11, first in element 1 (value 12)"),
    "set index out of range": (lambda f: f["hex_bodies/medial_meniscus/node_sets/top"].__setitem__(0, 40),
                               "hex_bodies/medial_meniscus/node_sets/top: index out of range"),
    "spring node out of range": (lambda f: f["springs/mm_horn_1"].attrs.__setitem__("a_node", 99),
                                 "springs/mm_horn_1/a: node 99 out of range 0..11"),
    "inverted hex": (lambda f: f["hex_bodies/medial_meniscus/nodes"].__setitem__((7, 2), 1.0),
                     "hex_bodies/medial_meniscus/elements: 2 inverted element(s)"),
    "negative modulus": (lambda f: f["materials/soft/params"].attrs.__setitem__("E", -10.0),
                         "materials/soft: E = -10.0 must be > 0"),
    "missing material parameter": (lambda f: f["materials/meniscus/params"].attrs.__delitem__("G23"),
                                   "materials/meniscus: missing parameter 'G23'"),
    "zero duration": (lambda f: f["steps/settle"].attrs.__setitem__("duration", 0.0),
                      "steps/settle: duration = 0.0 must be > 0"),
    "non-monotonic table": (lambda f: f["contacts/pf/table"].__setitem__((2, 0), -1.0),
                            "contacts/pf/table: overclosure column not strictly increasing"),
}


@pytest.mark.parametrize("case", list(BROKEN))
def test_broken_deck_reported(deck, case):
    edit, expected = BROKEN[case]
    problems = _problems_after(deck, edit)
    assert problems, f"{case}: no problem reported"
    assert any(expected in p for p in problems), f"{case}: {problems}"


def test_not_a_file(tmp_path):
    assert "no such file" in check_deck(tmp_path / "x.kdeck")[0]
    (tmp_path / "x.kdeck").write_bytes(b"\x00" * 100)
    assert "not an HDF5 file" in check_deck(tmp_path / "x.kdeck")[0]


def test_corner_jacobians_of_unit_cube_and_mirror():
    nodes, els = hex_block(1, 1, 1, size=(2.0, 3.0, 4.0))
    np.testing.assert_allclose(hex_corner_jacobians(nodes, els), 24.0)
    # mirrored element (x -> -x) keeps node order, so every corner turns negative
    mirrored = nodes * [-1, 1, 1]
    np.testing.assert_allclose(hex_corner_jacobians(mirrored, els), -24.0)


def test_model_level_problems():
    m = tiny_model()
    m.hex_bodies[0].element_axes[1] = np.diag([1.0, 1.0, -1.0])
    m.springs[0].b.point = m.springs[0].a.point.copy()
    m.bodies.append(m.bodies[0])
    p = check_model(m)
    assert any("left-handed axes, first element 1" in x for x in p), p
    assert any("springs/ACLam_1: zero length" in x for x in p), p
    assert any("bodies/femur: duplicate name" in x for x in p), p

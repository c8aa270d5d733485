"""Native .kdeck: exact round trip, provenance, errors, and the documented hand-edit example."""
import filecmp
import re
from pathlib import Path

import h5py
import numpy as np
import pytest

from kneeprep.errors import DeckError
from kneeprep.formats.check import check_deck
from kneeprep.formats.compare import model_diff
from kneeprep.formats.examples import tiny_model
from kneeprep.formats.native import read_kdeck, read_provenance, write_kdeck

ROOT = Path(__file__).resolve().parents[1]
PROV = {"specimen": "s1", "condition": "intact", "case": "ap80", "created": "2026-01-01T00:00:00+00:00",
        "source_hashes": {"model.kdeck": "ab" * 32}}


def test_round_trip_field_by_field(tmp_path):
    m = tiny_model()
    write_kdeck(m, tmp_path / "a.kdeck", PROV)
    back = read_kdeck(tmp_path / "a.kdeck")
    assert model_diff(m, back) == []
    # dtypes kept
    assert back.hex_bodies[0].elements.dtype == np.int64
    assert back.bodies[0].surfaces["bone"].faces.dtype == np.int64
    assert isinstance(back.bodies[0].mass, float) and isinstance(back.bodies[0].fixed, bool)
    assert back.loads[0].amplitude == "ramp" and back.loads[0].relative_to is None
    assert back.contacts[0].table is None and back.contacts[2].table.shape == (3, 2)


def test_other_dtypes_survive(tmp_path):
    m = tiny_model()
    s = m.bodies[1].surfaces["bone"]
    s.faces = s.faces.astype(np.int32)
    s.vertices = s.vertices.astype(np.float32)
    m.hex_bodies[0].node_sets["top"] = m.hex_bodies[0].node_sets["top"].astype(np.uint16)
    write_kdeck(m, tmp_path / "a.kdeck")
    back = read_kdeck(tmp_path / "a.kdeck")
    assert model_diff(m, back) == []
    assert back.bodies[1].surfaces["bone"].faces.dtype == np.int32


def test_diff_detects_changes(tmp_path):
    m = tiny_model()
    write_kdeck(m, tmp_path / "a.kdeck")
    back = read_kdeck(tmp_path / "a.kdeck")
    back.springs[0].stiffness += 1.0
    back.hex_bodies[0].elements = back.hex_bodies[0].elements.astype(np.int32)
    d = model_diff(m, back)
    assert any("springs[0].stiffness" in x for x in d)
    assert any("elements: dtype" in x for x in d)


def test_write_read_write_byte_identical(tmp_path):
    m = tiny_model()
    write_kdeck(m, tmp_path / "a.kdeck", PROV)
    write_kdeck(read_kdeck(tmp_path / "a.kdeck"), tmp_path / "b.kdeck", PROV)
    assert filecmp.cmp(tmp_path / "a.kdeck", tmp_path / "b.kdeck", shallow=False)


def test_provenance_and_header(tmp_path):
    write_kdeck(tiny_model(), tmp_path / "a.kdeck", PROV)
    p = read_provenance(tmp_path / "a.kdeck")
    assert p["specimen"] == "s1" and p["condition"] == "intact" and p["case"] == "ap80"
    assert p["source_hashes"] == PROV["source_hashes"]
    assert p["created"] == PROV["created"] and p["kneeprep_version"]
    with h5py.File(tmp_path / "a.kdeck") as f:
        assert f.attrs["format"] == "kneeprep-deck" and f.attrs["schema_version"] == 1
        assert '"length": "mm"' in f.attrs["units"]
        assert list(f["springs"]) == ["ACLam_1", "mm_horn_1"]


def test_errors(tmp_path):
    with pytest.raises(DeckError, match="no such deck"):
        read_kdeck(tmp_path / "missing.kdeck")
    (tmp_path / "junk.kdeck").write_text("not hdf5")
    with pytest.raises(DeckError, match="not an HDF5 file"):
        read_kdeck(tmp_path / "junk.kdeck")
    p = tmp_path / "a.kdeck"
    write_kdeck(tiny_model(), p)
    with h5py.File(p, "r+") as f:
        del f["springs/ACLam_1/a_point"]
    with pytest.raises(DeckError, match="springs/ACLam_1/a_point: missing array"):
        read_kdeck(p)
    write_kdeck(tiny_model(), p)
    with h5py.File(p, "r+") as f:
        f.attrs["schema_version"] = 99
    with pytest.raises(DeckError, match="schema_version 99"):
        read_kdeck(p)
    write_kdeck(tiny_model(), p)
    with h5py.File(p, "r+") as f:
        f["steps/load"].attrs["duration"] = "long"
    with pytest.raises(DeckError, match="steps/load attribute 'duration'"):
        read_kdeck(p)


def test_bad_name_is_refused_and_nothing_left(tmp_path):
    m = tiny_model()
    m.springs[0].name = "ACL/am"
    with pytest.raises(DeckError, match="ACL/am"):
        write_kdeck(m, tmp_path / "a.kdeck")
    m = tiny_model()
    m.springs[1].name = m.springs[0].name
    with pytest.raises(DeckError, match="duplicate"):
        write_kdeck(m, tmp_path / "a.kdeck")
    assert list(tmp_path.iterdir()) == []


def _doc_example() -> str:
    text = (ROOT / "docs" / "native-format.md").read_text()
    block = re.search(r"<!-- hand-edit-example -->\s*```python\n(.*?)```", text, re.S)
    assert block, "hand-edit example block not found in docs/native-format.md"
    return block.group(1)


def test_doc_hand_edit_example(tmp_path):
    path = tmp_path / "tiny.kdeck"
    write_kdeck(tiny_model(), path)
    exec(compile(_doc_example(), "docs/native-format.md", "exec"), {"path": path})
    assert check_deck(path) == []
    m = read_kdeck(path)
    names = [s.name for s in m.springs]
    assert names == ["ACLam_1", "mm_horn_1", "ACLam_2"]
    new = m.springs[2]
    assert m.springs[0].stiffness == 6000.0 and new.stiffness == 6000.0
    assert new.slack_length == 29.5 and new.law == "blankevoort" and new.structure == "ACLam"
    np.testing.assert_array_equal(new.a.point, [3.0, 4.0, 30.0])
    np.testing.assert_array_equal(new.b.point, [-1.0, 7.0, 0.0])
    assert new.a.body == "femur" and new.b.body == "tibia"


def _pull_model(k=2000.0, e_l=0.03, L=30.0, force=140.0):
    """A ligament from a fixed body to a body free along z only, pulled into the linear region."""
    from kneeprep.model import model as M

    ground = M.RigidBody(name="ground", mass=1.0, com=np.zeros(3), inertia=np.eye(3), fixed=True)
    bone = M.RigidBody(name="bone", mass=1e-4, com=np.array([0.0, 0.0, L]), inertia=np.eye(3) * 1e-3)
    spring = M.Spring(name="LIG_1", structure="LIG", law="blankevoort",
                      a=M.Endpoint(body="ground", point=np.zeros(3)),
                      b=M.Endpoint(body="bone", point=np.array([0.0, 0.0, L])),
                      stiffness=k, slack_length=L, linear_strain=e_l)
    hold = [M.Load(name=f"hold_{kind[11:]}_{i}", kind=kind, body="bone", axis=ax.copy(), magnitude=0.0,
                   point=np.array([0.0, 0.0, L]))
            for kind in ("prescribed_translation", "prescribed_rotation") for i, ax in enumerate(np.eye(3))
            if not (kind == "prescribed_translation" and i == 2)]
    amp = M.Amplitude(name="ramp", time=np.array([0.0, 0.025, 0.05]), value=np.array([0.0, 1.0, 1.0]))
    pull = M.Load(name="pull", kind="force", body="bone", vector=np.array([0.0, 0.0, 1.0]),
                  point=np.array([0.0, 0.0, L]), magnitude=force, amplitude="ramp")
    return M.Model(name="pull", bodies=[ground, bone], springs=[spring], amplitudes=[amp], loads=[pull] + hold,
                   steps=[M.Step(name="pull", duration=0.05, damping=1000.0)])


def test_hand_edited_deck_runs_in_the_solver(tmp_path):
    """Change a stiffness with h5py alone, then solve the deck: the result follows the new k."""
    run = pytest.importorskip("kneeprep.solver.run", reason="kneeprep.solver.run not importable yet")
    path = tmp_path / "pull.kdeck"
    write_kdeck(_pull_model(), path)
    with h5py.File(path, "r+") as f:
        f["springs/LIG_1"].attrs["stiffness"] = 4000.0
    assert check_deck(path) == []
    res = run.solve_deck(path, tmp_path / "out", progress=False)
    # linear region: F = k (e - e_l) -> e = F / k + e_l
    e = 140.0 / 4000.0 + 0.03
    dz = res.body_poses[-1, res.body_names.index("bone"), 2, 3]
    assert dz == pytest.approx(30.0 * e, rel=0.01)
    assert res.spring_forces[-1, 0] == pytest.approx(140.0, rel=0.01)


def test_registry_by_suffix_and_name(tmp_path):
    from kneeprep import formats

    assert formats.format_for("a/b/case.kdeck") == "kdeck"
    assert formats.format_for("case.INP") == "abaqus"
    with pytest.raises(DeckError, match="no deck format for suffix '.feb'"):
        formats.format_for("case.feb")
    with pytest.raises(DeckError, match="unknown deck format"):
        formats.format_for("case.kdeck", "nastran")
    m = tiny_model()
    formats.write(m, tmp_path / "t.kdeck")
    assert model_diff(m, formats.read(tmp_path / "t.kdeck")) == []
    formats.write(m, tmp_path / "t.inp", dialect="calculix")
    assert formats.read(tmp_path / "t.inp")["keywords"][0]["keyword"] == "HEADING"

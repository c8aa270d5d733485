"""specimen.yaml validation: every problem named by its key path."""
from pathlib import Path

import pytest

from kneeprep.errors import SpecimenError
from kneeprep.specimen import load_specimen


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "specimen.yaml"
    p.write_text(text)
    return p


def test_minimal_surfaces_specimen_resolves_relative_paths(tmp_path):
    for s in ("femur", "tibia"):
        (tmp_path / f"{s}.stl").write_bytes(b"x")
    p = _write(tmp_path, """
specimen: {id: k1, side: left}
structures: [femur, tibia]
surfaces:
  files: {femur: femur.stl, tibia: tibia.stl}
""")
    spec = load_specimen(p)
    assert spec.id == "k1" and spec.side == "left"
    assert spec.starts_from == "surfaces"
    assert spec.data.surfaces.files["femur"] == (tmp_path / "femur.stl").resolve()


def test_missing_image_named_by_key(tmp_path):
    p = _write(tmp_path, """
specimen: {id: k1, side: right}
images:
  ct: {path: ct.nii.gz}
  mr: {path: nowhere/mr.nii.gz}
""")
    (tmp_path / "ct.nii.gz").write_bytes(b"x")
    with pytest.raises(SpecimenError) as e:
        load_specimen(p)
    assert len(e.value.problems) == 1
    assert e.value.problems[0].startswith("images.mr.path: file not found:")
    assert "nowhere/mr.nii.gz" in e.value.problems[0]


def test_unknown_keys_and_wrong_types_each_reported(tmp_path):
    p = _write(tmp_path, """
specimen: {id: k1, side: middle, colour: red}
imagez: {}
surfaces: {scale: -2}
""")
    with pytest.raises(SpecimenError) as e:
        load_specimen(p)
    probs = "\n".join(e.value.problems)
    assert "specimen.side:" in probs
    assert "specimen.colour: unknown key" in probs
    assert "imagez: unknown key" in probs
    assert "surfaces.scale:" in probs
    assert len(e.value.problems) == 4


def test_missing_required_and_unknown_structure(tmp_path):
    p = _write(tmp_path, """
specimen: {side: right}
structures: [femur, kneecap]
""")
    with pytest.raises(SpecimenError) as e:
        load_specimen(p)
    probs = "\n".join(e.value.problems)
    assert "specimen.id: required key missing" in probs
    assert "structures:" in probs and "kneecap" in probs


def test_nothing_to_start_from(tmp_path):
    p = _write(tmp_path, "specimen: {id: k1, side: right}\n")
    with pytest.raises(SpecimenError) as e:
        load_specimen(p)
    assert "nothing to start from" in str(e.value)


def test_invalid_yaml_says_where(tmp_path):
    p = _write(tmp_path, "specimen: {id: k1, side: right\nimages: [\n")
    with pytest.raises(SpecimenError) as e:
        load_specimen(p)
    assert "not valid YAML at line" in str(e.value)


def test_label_mapping_checked(tmp_path):
    (tmp_path / "l.nrrd").write_bytes(b"x")
    p = _write(tmp_path, """
specimen: {id: k1, side: right}
labels:
  - path: l.nrrd
    mapping: {femur: 5, tibia: 5}
""")
    with pytest.raises(SpecimenError) as e:
        load_specimen(p)
    assert "labels[0].mapping" in str(e.value) and "share one label value" in str(e.value)

"""Tests of the open-sheet plate templates (templates/<structure>_open, MeshParams.
open_plate_template): stored, valid, finer at the rim, and used by morph_template only when the
target is an open articular sheet."""
import numpy as np
import pytest

from kneeprep.errors import MeshError
from kneeprep.geometry import morph as M
from kneeprep.geometry import templates as T
from kneeprep.geometry.mesh_params import MeshParams
from kneeprep.geometry.param2d import boundary_loop
from kneeprep.geometry.templates import face_nodes, load_open_template, load_template
from kneeprep.model.model import TriSurface

OPEN = ["medial_tibial_cartilage", "lateral_tibial_cartilage"]


def _n_rim(t):
    """Rim nodes of the articular face (its boundary loop)."""
    return len(boundary_loop(face_nodes(t.elements, t.surfaces["articular"]), t.nodes))


@pytest.mark.parametrize("s", OPEN)
def test_open_template_is_a_valid_finer_plate(s):
    own, t = load_template(s), load_open_template(s)
    assert t is not None and t.kind == "plate" and t.name == s + T.OPEN_SUFFIX
    assert set(t.face_parts) == set(own.face_parts)
    assert set(t.node_sets) == set(own.node_sets) and set(t.surfaces) == set(own.surfaces)
    assert T.hex_corner_jacobians(t.nodes, t.elements).min() > 0.5
    assert t.params["n_layers"] >= 2
    # the same plate outline and thickness, more cells round the rim (96 against 72)
    for k in ("semi_ap", "semi_ml", "thickness", "n_layers", "dome"):
        assert t.params[k] == own.params[k]
    assert _n_rim(own) == 4 * own.params["n_core"] == 72
    assert _n_rim(t) == 4 * t.params["n_core"] == 96
    # same volume as the structure's own template (both O-grids of one ellipse, ~0.3 %)
    v_own = M.hex_volume(own.nodes, own.elements); v = M.hex_volume(t.nodes, t.elements)
    assert v == pytest.approx(v_own, rel=0.01)


def test_no_open_template_gives_none(tmp_path):
    assert load_open_template("patellar_cartilage") is None
    assert load_open_template("medial_meniscus") is None
    assert load_open_template("medial_tibial_cartilage", tmp_path) is None


def test_open_template_of_the_wrong_kind_is_refused(tmp_path):
    T.write_template(load_template("medial_meniscus"),
                     tmp_path / "medial_tibial_cartilage_open.vtu")
    with pytest.raises(MeshError, match="must be a plate"):
        load_open_template("medial_tibial_cartilage", tmp_path)


def test_open_sheet_uses_the_open_template(plate_sheet):
    t, sheet, bone = plate_sheet
    ot = load_open_template("medial_tibial_cartilage")
    res = M.morph_template(t, sheet, bone, MeshParams(frame="opensim"), open_template=ot)
    rep = res.report
    assert rep["target_open_sheet"] and rep["open_template"] == ot.name
    assert rep["template"] == ot.name and len(res.elements) == len(ot.elements)
    assert rep["quality"]["n_inverted"] == 0
    assert rep["open_plate_relax"]["options"]["trim_factor"] == 1.5
    assert rep["open_plate_relax"]["options"]["rim_cell"] == 0.6
    # the sheet-to-bone prisms of this plate are the template's volume (+1.0 % for the domed
    # plate's vertex normals, test_morph); the mesh holds the plate
    v0 = M.hex_volume(t.nodes, t.elements)
    assert rep["volume_mesh_mm3"] == pytest.approx(v0, rel=0.02)
    assert abs(rep["volume_error"]) < 0.02
    # the sets come from the open template
    assert len(res.node_sets["articular"]) == len(ot.node_sets["articular"])


def test_closed_target_ignores_the_open_template(plate_sheet):
    t, _, _ = plate_sheet
    q = np.concatenate([face_nodes(t.elements, t.surfaces[p]) for p in t.face_parts])
    f = np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]])
    used, inv = np.unique(f, return_inverse=True)
    closed = TriSurface(t.nodes[used] * 1.05, inv.reshape(-1, 3))
    res = M.morph_template(t, closed, None, MeshParams(frame="opensim"),
                           open_template=load_open_template("medial_tibial_cartilage"))
    assert not res.report["target_open_sheet"] and res.report["open_template"] is None
    assert res.report["template"] == t.name and len(res.elements) == len(t.elements)


def test_open_template_must_be_a_plate(plate_sheet):
    t, sheet, bone = plate_sheet
    with pytest.raises(MeshError, match="expected a plate"):
        M.morph_template(t, sheet, bone, MeshParams(frame="opensim"),
                         open_template=load_template("femoral_cartilage"))


@pytest.mark.slow
def test_lenhart2015_medial_tibial_cartilage_meets_every_target(tmp_path):
    """The lenhart2015 medial tibial sheet (27.6 % of its area thinner than 0.6 mm, 6.9 % of its
    volume): with the open template the sliver is trimmed at ~0.32 mm and the volume target is
    met with the others (-6.6 % with the shared 72-rim-cell template and the 0.6 mm trim)."""
    import json
    import warnings
    from pathlib import Path

    from kneeprep.geometry.mesh_stage import run_mesh
    data = Path(__file__).resolve().parent / "data" / "meshing" / "lenhart2015"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = run_mesh(data, ["medial_tibial_cartilage"], MeshParams(frame="opensim"),
                       tmp_path / "mesh")
    rep = json.loads(Path(res["quality"]).read_text())["structures"]["medial_tibial_cartilage"]
    assert rep["open_template"] == "medial_tibial_cartilage_open"
    assert rep["open_plate_relax"]["trim"]["rim_thickness_mm"] < 0.4
    assert all(rep["checks"].values()), (rep["checks"], rep["quality"], rep["volume_error"])


def test_left_knee_open_sheet_mirrors_the_open_template(plate_sheet):
    """The mirror image of the open-sheet test case (z -> -z) with side 'left': the open
    template is mirrored like the structure's own, 0 inverted, the plate's volume."""
    t, sheet, bone = plate_sheet
    mz = np.array([1.0, 1.0, -1.0])
    sh = TriSurface(np.asarray(sheet.vertices) * mz, np.asarray(sheet.faces)[:, ::-1])
    bo = TriSurface(np.asarray(bone.vertices) * mz, np.asarray(bone.faces)[:, ::-1])
    ot = load_open_template("medial_tibial_cartilage")
    res = M.morph_template(t, sh, bo, MeshParams(frame="opensim", side="left"),
                           open_template=ot)
    rep = res.report
    assert rep["open_template"] == ot.name and rep["mirrored"]
    assert rep["quality"]["n_inverted"] == 0 and len(res.elements) == len(ot.elements)
    assert rep["volume_mesh_mm3"] == pytest.approx(M.hex_volume(t.nodes, t.elements), rel=0.02)

"""Landmark readers (Slicer markups JSON, legacy .fcsv, CSV), frames, snapping and bad input."""
from pathlib import Path

import numpy as np
import pytest

from kneeprep.errors import KneeprepError
from kneeprep.model.landmarks import Landmarks, read_landmarks, snap_to_bone

DATA = Path(__file__).parent / "data" / "model"


def test_markups_ras_converted_to_lps():
    lm = read_landmarks(DATA / "markups_ras.mrk.json")
    assert lm.frame == "LPS"
    np.testing.assert_allclose(lm.get("ACLam_femur"), [-10.0, 20.0, 30.0])
    np.testing.assert_allclose(lm.get("ACLam_tibia"), [1.5, -2.5, -3.0])


def test_markups_lps_kept_and_frame_override():
    np.testing.assert_allclose(read_landmarks(DATA / "markups_lps.mrk.json").get("LCL_femur"), [1, 2, 3])
    np.testing.assert_allclose(read_landmarks(DATA / "markups_lps.mrk.json", frame="RAS").get("LCL_femur"), [-1, -2, 3])


def test_fcsv_header_coordinate_system():
    lm = read_landmarks(DATA / "legacy.fcsv")  # CoordinateSystem = 0 (RAS)
    np.testing.assert_allclose(lm.get("MCL_femur"), [-10, 20, 30])
    np.testing.assert_allclose(lm.get("MCL_tibia"), [-4, -5, 6])
    np.testing.assert_allclose(read_landmarks(DATA / "legacy_lps.fcsv").get("PT_patella"), [10, -20, 30])


def test_csv_frame_column_default_lps():
    lm = read_landmarks(DATA / "points.csv")
    np.testing.assert_allclose(lm.get("A"), [-1, -2, 3])
    np.testing.assert_allclose(lm.get("B"), [1, 2, 3])
    np.testing.assert_allclose(lm.get("C"), [-4, 5.5, 6])


def test_transform_applied_and_recorded():
    T = np.eye(4)
    T[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    T[:3, 3] = [5, 0, 0]
    lm = read_landmarks(DATA / "markups_lps.mrk.json", transform=T)
    np.testing.assert_allclose(lm.get("LCL_femur"), [5 - 2, 1, 3])
    assert lm.frame == "model" and "LPS->model" in lm.transforms


def test_bad_inputs():
    with pytest.raises(KneeprepError, match="duplicate"):
        read_landmarks(DATA / "duplicate.csv")
    with pytest.raises(KneeprepError, match="unknown landmark"):
        read_landmarks(DATA / "points.csv").get("nope")
    with pytest.raises(KneeprepError, match="not found"):
        read_landmarks(DATA / "missing.csv")
    with pytest.raises(KneeprepError, match="unknown landmark file type"):
        read_landmarks(DATA / "SOURCE.md")


def test_region_order():
    lm = Landmarks({"X_femur_2": np.ones(3), "X_femur_1": np.zeros(3), "X_femur_10": 2 * np.ones(3)})
    r = lm.region("X_femur")
    np.testing.assert_allclose(r[:, 0], [0, 1, 2])
    assert lm.region("Y_tibia") is None


@pytest.fixture(scope="module")
def bones():
    from kneeprep.model.assemble import lenhart2015_surfaces
    s = lenhart2015_surfaces()
    return {"femur": s["femur"], "tibia": s["tibia"], "patella": s["patella"]}


def _surface_point(surf, k=100):
    import trimesh
    m = trimesh.Trimesh(surf.vertices, surf.faces, process=False)
    f = k
    c = surf.vertices[surf.faces[f]].mean(axis=0)
    return c, m.face_normals[f]


def test_snap_reports_distance(bones):
    c, n = _surface_point(bones["tibia"], 500)
    p = c + 2.0 * n
    q, d = snap_to_bone(p, "tibia", bones)
    assert d[0] == pytest.approx(2.0, abs=0.3)
    assert np.linalg.norm(q[0] - c) < 2.5


def test_snap_wrong_bone_and_far(bones):
    c, n = _surface_point(bones["tibia"], 500)
    with pytest.raises(KneeprepError, match="closer to tibia"):
        snap_to_bone(c + 0.1 * n, "patella", bones, max_distance=200.0)
    with pytest.raises(KneeprepError, match="far from any bone"):
        snap_to_bone(c + 60.0 * n, "tibia", bones)
    with pytest.raises(KneeprepError, match="unknown bone"):
        snap_to_bone(c, "humerus", bones)


def test_ligament_from_landmarks_and_errors(bones):
    """Digitized attachments produce springs with snap distances; a wrong-bone landmark fails."""
    from kneeprep.model.assemble import build_model, lenhart2015_surfaces
    from kneeprep.model.library import atlas_bundles_for, read_ligament_table
    from kneeprep.model.params import LigamentsParams, MaterialsParams
    surfs = lenhart2015_surfaces()
    ident = MaterialsParams(anatomical_frames="identity")
    rows = atlas_bundles_for("PT", read_ligament_table())
    pts = {f"PT_patella_{i + 1}": r.point_a for i, r in enumerate(rows)}
    pts.update({f"PT_tibia_{i + 1}": r.point_b for i, r in enumerate(rows)})
    lm = Landmarks(pts, "model")
    model, rep = build_model(surfs, ligaments=LigamentsParams(structures=["PT"], snap_max_distance=10.0), landmarks=lm, materials=ident)
    assert len(model.springs) == 6 and not any(s.estimated for s in model.springs)
    assert all("snap_a_mm" in r and r["snap_a_mm"] < 10.0 for r in rep["springs"])
    # a tibial point labelled as a patellar attachment
    bad = dict(pts)
    bad["PT_patella_1"] = rows[0].point_b
    with pytest.raises(KneeprepError, match="closer to tibia|wrong bone"):
        build_model(surfs, ligaments=LigamentsParams(structures=["PT"], snap_max_distance=10.0),
                    landmarks=Landmarks(bad, "model"), materials=ident)
    with pytest.raises(KneeprepError, match="only one attachment"):
        build_model(surfs, ligaments=LigamentsParams(structures=["PT"]),
                    landmarks=Landmarks({k: v for k, v in pts.items() if "patella" in k}, "model"), materials=ident)
    with pytest.raises(KneeprepError, match="no landmarks named ALS"):
        build_model(surfs, ligaments=LigamentsParams(structures=["ALS"]), materials=ident)


def test_digitized_lcl_on_the_fibular_head_stays_there():
    """The LCL and PFL insert on the fibula, which rides on the tibia body: a digitized point on
    the fibular head is snapped to the fibula (distance ~0), not dragged to the tibia (5.9 mm
    away in lenhart2015, beyond the 5 mm snap limit: it used to be refused as far from any bone)."""
    from kneeprep.model.assemble import build_model, lenhart2015_surfaces
    from kneeprep.model.params import LigamentsParams, MaterialsParams
    surfs = lenhart2015_surfaces()
    fib = surfs["fibula"]
    top = fib.vertices[np.argsort(fib.vertices[:, 1])[-1]]          # fibular head apex
    c, _ = _surface_point(surfs["femur"], 200)
    lm = Landmarks({"LCL_femur": c, "LCL_tibia": top}, "model")
    model, rep = build_model(surfs, ligaments=LigamentsParams(structures=["LCL"]), landmarks=lm,
                             materials=MaterialsParams(anatomical_frames="identity"))
    for s, r in zip(model.springs, rep["springs"]):
        assert np.linalg.norm(s.b.point - top) < 0.5 and r["snap_b_mm"] < 0.5, (s.b.point, r)

"""Synthesis helpers and the shipped sample specimen files: partial volume against analytic
fractions, landmarks inside the right structures, truth.json consistent with the images."""
import json
from pathlib import Path

import numpy as np
import pytest
import SimpleITK as sitk

from kneeprep.imaging.io import read_image
from kneeprep.imaging.register import rigid_matrix
from kneeprep.imaging.synth import (label_fractions, majority_labels, make_grid, partial_volume,
                                    read_markups, write_markups)
from kneeprep.structures import DEFAULT_LABELS as L

SAMPLE = Path(__file__).resolve().parents[1] / "sample_images" / "sample_knee"


def _halfspace(n=40, sp=0.25, x0=3.1):
    """Label 1 where x < x0 (mm) on a fine grid."""
    a = np.zeros((8, 8, n), np.uint8)
    x = (np.arange(n) + 0.5) * sp
    a[:, :, x < x0] = 1
    img = sitk.GetImageFromArray(a)
    img.SetSpacing([sp] * 3)
    img.SetOrigin([sp / 2] * 3)
    return img


def test_partial_volume_matches_analytic_fraction():
    src = _halfspace()                      # boundary at x = 3.1 mm, 0.25 mm source voxels
    grid = make_grid([0.5, 0.5, 0.5], [1.0, 1.0, 1.0], [10, 2, 2])   # 1 mm voxels: [0,1], [1,2], ...
    fr = label_fractions(src, grid, [1], factor=4)[0][0, 0]
    # voxel [3, 4] mm holds the boundary at 3.1; sub-samples at 3.125, 3.375, ... -> 0/4 inside;
    # with 0.25 mm source voxels the staircase boundary sits at 3.0 (centre 2.875 inside, 3.125 not)
    np.testing.assert_allclose(fr[:3], 1.0)
    np.testing.assert_allclose(fr[3], 0.0)
    fr8 = label_fractions(src, make_grid([0.5, 0.5, 0.5], [1.0, 1.0, 1.0], [10, 2, 2]), [1], factor=8)[0][0, 0]
    np.testing.assert_allclose(fr8[3], 0.0)
    # shift the grid by half a voxel: voxel [2.5, 3.5] is half inside
    fr = label_fractions(src, make_grid([0.0, 0.5, 0.5], [1.0, 1.0, 1.0], [10, 2, 2]), [1], factor=4)[0][0, 0]
    assert fr[3] == pytest.approx(0.5)


def test_majority_labels_identity_grid():
    truth = read_image(SAMPLE / "SAG_3D_DESS_RIGHT_bones_cart_men_fib-label.nrrd")
    roi = sitk.RegionOfInterest(truth, [40, 40, 20], [150, 150, 60])
    got = majority_labels(roi, roi, list(range(1, 11)), factor=3)
    np.testing.assert_array_equal(got, sitk.GetArrayFromImage(roi))


def test_partial_volume_through_transform():
    src = _halfspace()
    t = rigid_matrix([0, 0, 0], [1.0, 0, 0])       # grid point p samples the source at p + 1 mm x
    v = partial_volume(sitk.Cast(src, sitk.sitkFloat32), make_grid([0.5, 0.5, 0.5], [1, 1, 1], [10, 2, 2]),
                       4, grid_to_value=t)[0, 0]
    np.testing.assert_allclose(v[:2], 1.0)
    np.testing.assert_allclose(v[2:], 0.0)


def test_markups_round_trip_and_ras(tmp_path):
    p = tmp_path / "pts.mrk.json"
    write_markups(p, {"a": [1.0, 2.0, 3.0]})
    doc = json.loads(p.read_text())
    assert doc["markups"][0]["coordinateSystem"] == "LPS"
    np.testing.assert_allclose(read_markups(p)["a"], [1, 2, 3])
    doc["markups"][0]["coordinateSystem"] = "RAS"
    p.write_text(json.dumps(doc))
    np.testing.assert_allclose(read_markups(p)["a"], [-1, -2, 3])


def test_sample_landmarks_lie_in_their_structures():
    truth = read_image(SAMPLE / "SAG_3D_DESS_RIGHT_bones_cart_men_fib-label.nrrd")
    a = sitk.GetArrayViewFromImage(truth)
    pts = read_markups(SAMPLE / "landmarks.mrk.json")

    def label_at(p):
        i, j, k = truth.TransformPhysicalPointToIndex(tuple(float(v) for v in p))
        return int(a[k, j, i])

    for bone in ("femur", "tibia", "patella", "fibula"):
        assert label_at(pts[f"{bone}_seed"]) == L[bone]
    for name in ("femur_medial_epicondyle", "femur_lateral_epicondyle"):
        assert label_at(pts[name]) == L["femur"]
    # right knee, LPS: medial is +x
    assert pts["femur_medial_epicondyle"][0] > pts["femur_lateral_epicondyle"][0] + 50
    assert pts["tibia_plateau_medial"][0] > pts["tibia_plateau_lateral"][0] + 20
    assert pts["femur_shaft"][2] > pts["tibia_plateau_medial"][2] + 40 > pts["tibia_shaft"][2] + 40
    assert pts["patella_superior_pole"][2] > pts["patella_inferior_pole"][2] + 20
    assert pts["patella_anterior"][1] < pts["femur_seed"][1] - 20     # anterior = -y


def test_sample_truth_consistent_with_images():
    truth = json.loads((SAMPLE / "truth.json").read_text())
    m = np.asarray(truth["mr_to_ct"])
    np.testing.assert_allclose(m @ np.asarray(truth["ct_to_mr"]), np.eye(4), atol=1e-9)
    s = truth["settings"]
    np.testing.assert_allclose(m, rigid_matrix(s["misalignment_rot_deg_xyz"], s["misalignment_translation_mm"],
                                               np.asarray(s["ct_box_mm"]).mean(0)), atol=1e-12)
    ct, mr = read_image(SAMPLE / "ct.nii.gz"), read_image(SAMPLE / "mr.nii.gz")
    for img, g in ((ct, truth["ct_geometry"]), (mr, truth["mr_geometry"])):
        assert list(img.GetSize()) == g["size"]
        np.testing.assert_allclose(img.GetOrigin(), g["origin"], atol=1e-4)
    a = sitk.GetArrayViewFromImage(ct)
    assert a.dtype == np.int16 and a.max() > 1000 and abs(np.median(a) - 40) < 20
    total = sum(p.stat().st_size for p in SAMPLE.iterdir() if p.is_file())
    assert total < 10e6

"""End-to-end on the sample specimen: the registration recovers the known misalignment
(truth.json) and the segmentation matches the original label map (Dice)."""
import json
from pathlib import Path

import numpy as np
import pytest
import SimpleITK as sitk

from kneeprep.imaging.io import read_image
from kneeprep.imaging.register import rotation_angle_deg
from kneeprep.imaging.stage import run_images, run_segment
from kneeprep.imaging.synth import majority_labels
from kneeprep.structures import BONES, DEFAULT_LABELS as L, STRUCTURES

SAMPLE = Path(__file__).resolve().parents[1] / "sample_images" / "sample_knee"
TRUTH = SAMPLE / "SAG_3D_DESS_RIGHT_bones_cart_men_fib-label.nrrd"
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    out = tmp_path_factory.mktemp("sample_build")
    reg = run_images(SAMPLE / "ct.nii.gz", SAMPLE / "mr.nii.gz", None, out / "images")
    seg = run_segment(out / "images", None, None, SAMPLE / "landmarks.mrk.json", out / "segment")
    return out, reg, seg


@pytest.fixture(scope="module")
def truth_ct(built):
    """Truth on the CT grid: the label covering the largest part of each CT voxel (27 sub-samples)."""
    out = built[0]
    return majority_labels(read_image(TRUTH), read_image(out / "images" / "ct.nii.gz"),
                           list(range(1, 11)), factor=3)


def _dice(a, b):
    return float(2 * (a & b).sum() / (a.sum() + b.sum()))


def test_registration_recovers_known_misalignment(built):
    out, reg, _ = built
    truth = json.loads((SAMPLE / "truth.json").read_text())
    m_true = np.asarray(truth["mr_to_ct"])
    on_disk = json.loads((out / "images" / "registration.json").read_text())
    m_est = np.asarray(on_disk["mr_to_ct"]["matrix"])
    np.testing.assert_allclose(np.asarray(on_disk["ct_to_mr"]["matrix"]) @ m_est, np.eye(4), atol=1e-9)
    rot_err = rotation_angle_deg(np.linalg.inv(m_est) @ m_true)
    # point error over the MR field of view (corners of the CT-frame box the MR covers)
    box = np.asarray(truth["settings"]["mr_box_ct_mm"])
    p_ct = np.array([[x, y, z, 1.0] for x in box[:, 0] for y in box[:, 1] for z in box[:, 2]])
    p_mr = p_ct @ np.linalg.inv(m_true).T
    err = np.linalg.norm((p_mr @ m_est.T - p_ct)[:, :3], axis=1)
    print(f"\nregistration: rotation error {rot_err:.3f} deg, point error max {err.max():.3f} mm "
          f"(mean {err.mean():.3f}) over the MR box corners; metric {on_disk['metric_initial']:.3f} -> "
          f"{on_disk['metric_final']:.3f}; iterations {on_disk['iterations_per_level']}")
    assert rot_err < 0.5
    assert err.max() < 0.5
    # the resampled MR is on the CT grid
    ct, mr = read_image(out / "images" / "ct.nii.gz"), read_image(out / "images" / "mr.nii.gz")
    assert ct.GetSize() == mr.GetSize() and np.allclose(ct.GetOrigin(), mr.GetOrigin())


def test_segmentation_dice_against_label_map(built, truth_ct):
    out, _, seg = built
    lab_img = read_image(out / "segment" / "labels.nii.gz")
    lab = sitk.GetArrayFromImage(lab_img)
    truth_img = read_image(TRUTH)
    # (a) on the CT grid: truth = label covering the largest part of each CT voxel
    tr = truth_ct
    # (b) on the original label grid (nearest-neighbour resampling of our labels), inside the CT FOV
    t0 = sitk.GetArrayFromImage(truth_img)
    back = sitk.GetArrayFromImage(sitk.Resample(lab_img, truth_img, sitk.Transform(), sitk.sitkNearestNeighbor, 0))
    ones = sitk.Image(lab_img.GetSize(), sitk.sitkUInt8) + 1
    ones.CopyInformation(lab_img)
    fov = sitk.GetArrayFromImage(sitk.Resample(ones, truth_img, sitk.Transform(), sitk.sitkNearestNeighbor, 0)) > 0
    rows = []
    for s in STRUCTURES:
        d_ct = _dice(lab == L[s], tr == L[s])
        d_orig = _dice((back == L[s]) & fov, (t0 == L[s]) & fov)
        rows.append((s, d_ct, d_orig))
        assert seg["structures"][s]["voxels"] == int((lab == L[s]).sum())
    print("\nDice (CT grid, original grid):\n" + "\n".join(f"  {s:26s} {a:.3f} {b:.3f}" for s, a, b in rows))
    for s, d_ct, d_orig in rows:
        need = 0.95 if s in BONES else 0.80
        assert d_ct >= need, (s, d_ct)
        assert d_orig >= need, (s, d_orig)


def test_user_label_map_replaces_structure_as_is(built, truth_ct, tmp_path):
    out, _, _ = built
    ct = read_image(out / "images" / "ct.nii.gz")
    # the truth patella on the CT grid, given as a user label map (label 3 in the user's map)
    tr = np.where(truth_ct == L["patella"], 1, 0)
    user = sitk.GetImageFromArray(np.where(tr > 0, 3, 0).astype(np.uint8))
    user.CopyInformation(ct)
    path = tmp_path / "patella_user.nrrd"
    sitk.WriteImage(user, str(path))
    rep = run_segment(out / "images", None, [{"path": path, "mapping": {"patella": 3}}],
                      SAMPLE / "landmarks.mrk.json", tmp_path / "seg")
    lab = sitk.GetArrayFromImage(read_image(tmp_path / "seg" / "labels.nii.gz"))
    np.testing.assert_array_equal(lab == L["patella"], tr > 0)
    assert rep["structures"]["patella"]["method"].startswith("user:")
    assert rep["structures"]["femur"]["method"].startswith("ct:")

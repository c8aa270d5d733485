"""Segmentation on small analytic phantoms: touching bones split by seeds, errors for missing
seeds, empty structures, mismatched user label maps; stage outputs are all-or-nothing."""
import json

import numpy as np
import pytest
import SimpleITK as sitk

from kneeprep.errors import ImageError
from kneeprep.imaging.io import write_image
from kneeprep.imaging.params import CTSegParams, MRSegParams, SegmentationParams
from kneeprep.imaging.segment import load_user_labels, segment_ct, segment_mr
from kneeprep.imaging.stage import run_segment
from kneeprep.structures import DEFAULT_LABELS as L

SP = 0.5  # mm


def _grid(arr):
    im = sitk.GetImageFromArray(arr)
    im.SetSpacing([SP] * 3)
    im.SetOrigin([-20.0, -20.0, -25.0])
    return im


def _balls():
    """Four balls (physical centres, radii in mm); femur and tibia overlap (touching bones)."""
    return {"femur": ((0.0, 0.0, 8.0), 8.0), "tibia": ((0.0, 0.0, -7.0), 8.0),
            "patella": ((0.0, -13.5, 10.0), 3.5), "fibula": ((-12.0, 4.0, -12.0), 3.0)}


def _phantom_ct(rng):
    shape = (100, 70, 80)   # z, y, x
    z, y, x = np.mgrid[:shape[0], :shape[1], :shape[2]].astype(float)
    p = np.stack([x * SP - 20.0, y * SP - 20.0, z * SP - 25.0], -1)
    truth = np.zeros(shape, np.uint8)
    hu = np.full(shape, 40.0)
    for name, (c, r) in _balls().items():
        d = np.linalg.norm(p - np.array(c), axis=-1)
        inside = d <= r
        truth[inside & (truth == 0)] = L[name]
        hu[inside] = np.where(d[inside] > r - 1.0, 1400.0, 300.0)
    hu += rng.normal(0, 10, shape)
    return _grid(hu.astype(np.float32)), truth


def _dice(a, b):
    return 2 * (a & b).sum() / (a.sum() + b.sum())


def test_touching_bones_split_by_seeds():
    ct, truth = _phantom_ct(np.random.default_rng(0))
    seeds = {k: [c] for k, (c, r) in _balls().items()}
    rep = {}
    lab = sitk.GetArrayFromImage(segment_ct(ct, CTSegParams(), seeds, rep))
    assert ["femur", "tibia"] in rep["watershed_split"]
    for name in ("patella", "fibula"):
        assert _dice(lab == L[name], truth == L[name]) > 0.9
    # femur/tibia: analytic balls; the split must follow the neck between them (z = 0.5 mm)
    for name in ("femur", "tibia"):
        assert _dice(lab == L[name], np.isin(truth, [L[name]])) > 0.95
    zf = np.argwhere(lab == L["femur"])[:, 0].min() * SP - 25.0
    zt = np.argwhere(lab == L["tibia"])[:, 0].max() * SP - 25.0
    assert -1.5 < zt < zf < 2.5


def test_missing_seeds_named():
    ct, _ = _phantom_ct(np.random.default_rng(1))
    with pytest.raises(ImageError, match="seed points for patella, fibula"):
        segment_ct(ct, CTSegParams(), {"femur": [[0, 0, 8]], "tibia": [[0, 0, -7]]})


def test_seed_outside_bone_named():
    ct, _ = _phantom_ct(np.random.default_rng(2))
    seeds = {k: [c] for k, (c, r) in _balls().items()}
    seeds["patella"] = [[15.0, 10.0, 20.0]]
    with pytest.raises(ImageError, match="seed patella .* from any bone voxel"):
        segment_ct(ct, CTSegParams(), seeds)


def test_ct_without_bone_is_rejected():
    ct = _grid(np.full((20, 20, 20), 40.0, np.float32))
    with pytest.raises(ImageError, match="no voxels above"):
        segment_ct(ct, CTSegParams(), {k: [c] for k, (c, r) in _balls().items()})


def test_empty_soft_structure_named():
    ct, truth = _phantom_ct(np.random.default_rng(3))
    mr = _grid(np.full(truth.shape, 75.0, np.float32) + np.random.default_rng(4).normal(0, 3, truth.shape).astype(np.float32))
    with pytest.raises(ImageError, match="cartilage came out empty"):
        segment_mr(mr, _grid(truth), MRSegParams(bias_correction=False))


def test_user_label_map_mismatch(tmp_path):
    ct, truth = _phantom_ct(np.random.default_rng(5))
    p = write_image(_grid(truth), tmp_path / "user.nrrd")
    with pytest.raises(ImageError, match=r"user.nrrd: labels of the mapping not found.*femur=42.*labels present: \[5, 6, 7, 8\]"):
        load_user_labels({"path": p, "mapping": {"femur": 42}}, ct)
    with pytest.raises(ImageError, match="unknown structure"):
        load_user_labels({"path": p, "mapping": {"femurr": 5}}, ct)
    got = load_user_labels({"path": p, "mapping": {"femur": 5, "fibula": 8}}, ct)
    np.testing.assert_array_equal(got["femur"], truth == 5)


def test_user_label_map_on_other_grid_is_resampled(tmp_path):
    ct, truth = _phantom_ct(np.random.default_rng(6))
    coarse = sitk.Resample(_grid(truth), [40, 35, 50], sitk.Transform(), sitk.sitkNearestNeighbor,
                           [-20.0, -20.0, -25.0], [1.0] * 3, [1, 0, 0, 0, 1, 0, 0, 0, 1], 0)
    p = write_image(coarse, tmp_path / "coarse.nii.gz")
    got = load_user_labels({"path": p, "mapping": {"tibia": 6}}, ct)
    assert _dice(got["tibia"], truth == 6) > 0.9


def test_run_segment_failure_keeps_previous_results(tmp_path):
    ct, truth = _phantom_ct(np.random.default_rng(7))
    images = tmp_path / "images"
    write_image(ct, images / "ct.nii.gz")
    out = tmp_path / "segment"
    out.mkdir()
    (out / "labels.nii.gz").write_bytes(b"previous")
    bad = write_image(_grid(truth), tmp_path / "user.nii.gz")
    with pytest.raises(ImageError, match="femur=99"):
        run_segment(images, SegmentationParams(), [{"path": bad, "mapping": {"femur": 99}}], None, out)
    assert (out / "labels.nii.gz").read_bytes() == b"previous"
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


def test_params_reject_unknown_keys():
    with pytest.raises(Exception, match="extra"):
        SegmentationParams.model_validate({"ct": {"bone_min_hu": 150, "bogus": 1}})


def test_labels_only_specimen(tmp_path):
    """No images: every structure from one user label map, written as it is (own label values)."""
    from kneeprep.structures import STRUCTURES
    arr = np.zeros((20, 20, 30), np.uint8)
    mapping = {}
    for n, s in enumerate(STRUCTURES):
        arr[2:6, 2:6, 1 + 3 * n:3 + 3 * n] = 20 + n
        mapping[s] = 20 + n
    p = write_image(_grid(arr), tmp_path / "all.nii.gz")
    rep = run_segment(None, SegmentationParams(), [{"path": p, "mapping": mapping}], None, tmp_path / "seg")
    lab = sitk.GetArrayFromImage(sitk.ReadImage(str(tmp_path / "seg" / "labels.nii.gz")))
    for n, s in enumerate(STRUCTURES):
        np.testing.assert_array_equal(lab == L[s], arr == 20 + n)
        assert rep["structures"][s]["voxels"] == 32
        assert rep["structures"][s]["volume_mm3"] == pytest.approx(32 * SP ** 3)
    with pytest.raises(ImageError, match="lack femur"):
        del mapping["femur"]
        run_segment(None, SegmentationParams(), [{"path": p, "mapping": mapping}], None, tmp_path / "seg2")
    assert not (tmp_path / "seg2").exists()


def test_run_images_ct_only(tmp_path):
    from kneeprep.imaging.stage import run_images
    ct, _ = _phantom_ct(np.random.default_rng(8))
    p = write_image(ct, tmp_path / "ct.nrrd")
    run_images(p, None, None, tmp_path / "images")
    assert (tmp_path / "images" / "ct.nii.gz").exists() and not (tmp_path / "images" / "mr.nii.gz").exists()
    assert json.loads((tmp_path / "images" / "registration.json").read_text())["mr_to_ct"] is None
    with pytest.raises(ImageError, match="missing.nii.gz: file not found"):
        run_images(p, tmp_path / "missing.nii.gz", None, tmp_path / "images")
    assert (tmp_path / "images" / "ct.nii.gz").exists()

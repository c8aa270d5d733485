"""Image IO: geometry of a real DICOM series against an independent pydicom reading, round
trips through NIfTI/NRRD/MHA, and bad input (missing, truncated, mixed series, unknown format)."""
from pathlib import Path
import shutil

import numpy as np
import pydicom
import pytest

from kneeprep.errors import ImageError
from kneeprep.imaging.io import (dicom_series, geometry, index_to_physical_matrix, physical_bounds,
                                 read_image, write_image)

DICOM = Path(__file__).parent / "data" / "imaging" / "mese_t2_echo1"


def _pydicom_geometry(folder):
    ds = [pydicom.dcmread(f) for f in sorted(folder.glob("*.dcm"))]
    row = np.array(ds[0].ImageOrientationPatient[:3], float)   # direction of increasing column index
    col = np.array(ds[0].ImageOrientationPatient[3:], float)   # direction of increasing row index
    normal = np.cross(row, col)
    ds.sort(key=lambda d: float(np.dot(np.array(d.ImagePositionPatient, float), normal)))
    pos = np.array([d.ImagePositionPatient for d in ds], float)
    dz = np.diff(pos @ normal)
    return ds, row, col, normal, pos, dz


def test_dicom_geometry_matches_pydicom():
    img = read_image(DICOM)
    ds, row, col, normal, pos, dz = _pydicom_geometry(DICOM)
    ps = [float(v) for v in ds[0].PixelSpacing]          # (row spacing, column spacing)
    assert img.GetSize() == (int(ds[0].Columns), int(ds[0].Rows), len(ds))
    np.testing.assert_allclose(img.GetSpacing()[:2], [ps[1], ps[0]], atol=1e-6)
    np.testing.assert_allclose(img.GetSpacing()[2], dz.mean(), atol=1e-3)
    np.testing.assert_allclose(img.GetSpacing()[2], float(ds[0].SpacingBetweenSlices), atol=1e-3)
    np.testing.assert_allclose(img.GetOrigin(), pos[0], atol=1e-4)
    d = np.array(img.GetDirection()).reshape(3, 3)
    np.testing.assert_allclose(d[:, 0], row, atol=1e-5)
    np.testing.assert_allclose(d[:, 1], col, atol=1e-5)
    np.testing.assert_allclose(d[:, 2], normal / np.linalg.norm(normal), atol=1e-5)
    # every slice's first voxel lands on that file's ImagePositionPatient
    m = index_to_physical_matrix(img)
    for k, p in enumerate(pos):
        np.testing.assert_allclose((m @ [0, 0, k, 1])[:3], p, atol=1e-3)
    # pixel data in the same order as pydicom's (slice k = k-th file along the normal)
    import SimpleITK as sitk
    arr = sitk.GetArrayFromImage(img)
    for k in (0, len(ds) - 1):
        ref = ds[k].pixel_array * float(getattr(ds[k], "RescaleSlope", 1)) + float(getattr(ds[k], "RescaleIntercept", 0))
        np.testing.assert_array_equal(arr[k], ref)


@pytest.mark.parametrize("suffix", [".nii.gz", ".nii", ".nrrd", ".nhdr", ".mha", ".mhd"])
def test_round_trip_keeps_geometry(tmp_path, suffix):
    img = read_image(DICOM)
    out = write_image(img, tmp_path / f"img{suffix}")
    back = read_image(out)
    g0, g1 = geometry(img), geometry(back)
    assert g0["size"] == g1["size"]
    for k in ("spacing", "origin", "direction"):
        np.testing.assert_allclose(g1[k], g0[k], atol=1e-5)
    import SimpleITK as sitk
    np.testing.assert_array_equal(sitk.GetArrayFromImage(back), sitk.GetArrayFromImage(img))
    leftovers = [p for p in tmp_path.iterdir() if ".tmp" in p.name]
    assert leftovers == []


def test_physical_bounds_of_known_grid():
    import SimpleITK as sitk
    img = sitk.Image([11, 21, 5], sitk.sitkUInt8)
    img.SetSpacing([0.5, 1.0, 2.0])
    img.SetOrigin([10.0, 0.0, -3.0])
    img.SetDirection([0, -1, 0, 1, 0, 0, 0, 0, 1])  # i -> +y, j -> -x
    b = physical_bounds(img)
    np.testing.assert_allclose(b, [[-10.0, 0.0, -3.0], [10.0, 5.0, 5.0]])


def test_missing_file(tmp_path):
    with pytest.raises(ImageError, match="nope.nii.gz: file not found"):
        read_image(tmp_path / "nope.nii.gz")


def test_unknown_format(tmp_path):
    p = tmp_path / "img.png"
    p.write_bytes(b"\x89PNG")
    with pytest.raises(ImageError, match="unknown image format"):
        read_image(p)


@pytest.mark.parametrize("suffix", [".nii", ".nii.gz", ".nrrd", ".mha"])
def test_truncated_file(tmp_path, suffix):
    p = write_image(read_image(DICOM), tmp_path / f"img{suffix}")
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])
    with pytest.raises(ImageError, match=rf"img{suffix.replace('.', '[.]')}.*truncated"):
        read_image(p)


def test_garbage_file(tmp_path):
    p = tmp_path / "img.nrrd"
    p.write_bytes(b"this is not an image\n" * 10)
    with pytest.raises(ImageError, match="img.nrrd: cannot read image"):
        read_image(p)


def test_dicom_folder_with_two_series(tmp_path):
    folder = tmp_path / "mixed"
    shutil.copytree(DICOM, folder)
    files = sorted(folder.glob("*.dcm"))
    uid2 = "1.2.826.0.1.3680043.8.498.1234567890"
    for f in files[:3]:
        ds = pydicom.dcmread(f)
        ds.SeriesInstanceUID = uid2
        ds.SOPInstanceUID = ds.SOPInstanceUID + ".9"
        ds.save_as(folder / ("x" + f.name))
    series = dicom_series(folder)
    assert len(series) == 2 and uid2 in series
    with pytest.raises(ImageError) as e:
        read_image(folder)
    msg = str(e.value)
    assert "2 DICOM series" in msg and uid2 in msg and "series_uid" in msg
    for uid in series:
        assert uid in msg
    img = read_image(folder, series_uid=uid2)
    assert img.GetSize()[2] == 3
    with pytest.raises(ImageError, match="no DICOM series with SeriesInstanceUID"):
        read_image(folder, series_uid="1.2.3")


def test_dicom_folder_with_missing_slice(tmp_path):
    folder = tmp_path / "gap"
    shutil.copytree(DICOM, folder)
    sorted(folder.glob("*.dcm"))[2].unlink()
    with pytest.raises(ImageError, match="uneven slice spacing"):
        read_image(folder)


def test_empty_folder(tmp_path):
    with pytest.raises(ImageError, match="no DICOM series"):
        read_image(tmp_path)

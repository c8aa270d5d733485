"""Read and write medical images with their physical geometry.

Formats: DICOM series (a folder), NIfTI (``.nii``, ``.nii.gz``), NRRD (``.nrrd``, ``.nhdr``),
MetaImage (``.mha``, ``.mhd``). Images are returned as ``SimpleITK.Image`` objects in ITK's LPS
physical space (mm): spacing, origin and direction cosines are kept as the file says.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from kneeprep.errors import ImageError
from kneeprep.io_util import atomic_path

#: File name endings read as single-file (or header + data) images.
SUFFIXES = (".nii", ".nii.gz", ".nrrd", ".nhdr", ".mha", ".mhd")


def _suffix(path: Path) -> str:
    name = path.name.lower()
    for s in sorted(SUFFIXES, key=len, reverse=True):
        if name.endswith(s):
            return s
    return path.suffix.lower()


def dicom_series(folder: str | os.PathLike) -> dict[str, list[str]]:
    """List the DICOM series in a folder.

    Parameters
    ----------
    folder : path
        A folder holding DICOM files (not searched recursively).

    Returns
    -------
    dict
        ``{series_instance_uid: [file, ...]}`` with files sorted along the slice normal by GDCM.
    """
    import SimpleITK as sitk

    folder = str(folder)
    uids = sitk.ImageSeriesReader.GetGDCMSeriesIDs(folder)
    return {uid: list(sitk.ImageSeriesReader.GetGDCMSeriesFileNames(folder, uid)) for uid in uids}


def _read_dicom(folder: Path, series_uid: str | None):
    import SimpleITK as sitk

    series = dicom_series(folder)
    if not series:
        raise ImageError(f"{folder}: no DICOM series found in this folder "
                         "(expected .dcm files of one series, or give a NIfTI/NRRD/MHA file)")
    if series_uid is None:
        if len(series) > 1:
            lines = "\n".join(f"  {uid} ({len(f)} files)" for uid, f in series.items())
            raise ImageError(f"{folder}: holds {len(series)} DICOM series:\n{lines}\n"
                             "choose one with series_uid (images.<ct|mr>.series_uid in specimen.yaml)")
        series_uid = next(iter(series))
    if series_uid not in series:
        raise ImageError(f"{folder}: no DICOM series with SeriesInstanceUID {series_uid!r}; "
                         f"present: {', '.join(series)}")
    files = series[series_uid]
    reader = sitk.ImageSeriesReader()
    reader.SetFileNames(files)
    try:
        img = reader.Execute()
    except RuntimeError as exc:
        raise ImageError(f"{folder}: cannot read DICOM series {series_uid}: {_first_line(exc)}") from None
    if len(files) > 1:
        _check_slice_spacing(folder, files, img)
    return img


def _check_slice_spacing(folder: Path, files: list[str], img) -> None:
    """GDCM takes the slice spacing from the first two slices; reject series with gaps or
    uneven spacing (a missing file) rather than returning a wrongly scaled volume."""
    import SimpleITK as sitk

    pos = []
    for f in files:
        r = sitk.ImageFileReader()
        r.SetFileName(f)
        r.ReadImageInformation()
        if not r.HasMetaDataKey("0020|0032"):
            return
        pos.append([float(v) for v in r.GetMetaData("0020|0032").split("\\")])
    pos = np.asarray(pos)
    normal = np.asarray(img.GetDirection()).reshape(3, 3)[:, 2]
    d = np.diff(pos @ normal)
    if len(d) and (np.ptp(d) > 0.01 * max(abs(d.mean()), 1e-6) + 1e-3):
        raise ImageError(f"{folder}: uneven slice spacing along the slice normal "
                         f"(min {d.min():.3f}, max {d.max():.3f} mm): a slice is missing or the "
                         "series mixes stacks")


def _first_line(exc: Exception) -> str:
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    # ITK messages: the useful part is usually the last "Description:" or the last line.
    for ln in lines:
        if ln.startswith("Description:"):
            return ln[len("Description:"):].strip()
    return lines[-1] if lines else type(exc).__name__


def _nifti_check(path: Path) -> None:
    """ITK's NIfTI reader does not notice a truncated file (it returns zeros or garbage): check
    that the data the header promises are all there (gzip streams are decompressed to count)."""
    import gzip
    import struct

    opener = gzip.open if path.name.lower().endswith(".gz") else open
    try:
        with opener(path, "rb") as fh:
            hdr = fh.read(540)
            if len(hdr) < 348:
                raise ImageError(f"{path}: truncated NIfTI header ({len(hdr)} bytes)")
            for end in "<>":
                n = struct.unpack(end + "i", hdr[:4])[0]
                if n in (348, 540):
                    break
            else:
                raise ImageError(f"{path}: not a NIfTI file (header size field {hdr[:4]!r})")
            if n == 348:
                dim = struct.unpack(end + "8h", hdr[40:56])
                bitpix = struct.unpack(end + "h", hdr[72:74])[0]
                offset = int(struct.unpack(end + "f", hdr[108:112])[0])
            else:
                dim = struct.unpack(end + "8q", hdr[16:80])
                bitpix = struct.unpack(end + "h", hdr[14:16])[0]
                offset = int(struct.unpack(end + "q", hdr[168:176])[0])
            nd = max(1, min(7, dim[0]))
            need = offset + int(np.prod([max(1, d) for d in dim[1:nd + 1]], dtype=np.int64)) * bitpix // 8
            have = len(hdr)
            while True:
                chunk = fh.read(1 << 22)
                if not chunk:
                    break
                have += len(chunk)
                if have >= need:
                    break
    except (OSError, EOFError, gzip.BadGzipFile) as exc:
        raise ImageError(f"{path}: cannot read image (unreadable or truncated file): {exc}") from None
    if have < need:
        raise ImageError(f"{path}: truncated NIfTI file: header promises {need} bytes, file holds {have}")


def read_image(path: str | os.PathLike, series_uid: str | None = None):
    """Read a 3-D image with its physical geometry.

    Parameters
    ----------
    path : path
        A DICOM folder, or a ``.nii``/``.nii.gz``/``.nrrd``/``.nhdr``/``.mha``/``.mhd`` file.
    series_uid : str, optional
        SeriesInstanceUID to read when a DICOM folder holds several series.

    Returns
    -------
    SimpleITK.Image
        3-D scalar image; spacing/origin in mm, direction cosines (LPS physical space).

    Raises
    ------
    ImageError
        Missing path, unknown format, unreadable or truncated file, several DICOM series and no
        ``series_uid``, not a 3-D scalar image.
    """
    import SimpleITK as sitk

    p = Path(path)
    if not p.exists():
        raise ImageError(f"{p}: file not found")
    if p.is_dir():
        img = _read_dicom(p, series_uid)
    else:
        suf = _suffix(p)
        if suf not in SUFFIXES + (".dcm",):
            raise ImageError(f"{p}: unknown image format {suf!r} (expected a DICOM folder or one of "
                             f"{', '.join(SUFFIXES)})")
        if suf in (".nii", ".nii.gz"):
            _nifti_check(p)
        try:
            img = sitk.ReadImage(str(p))
            # Force the pixel buffer to be fully decoded now (truncated data fails here).
            sitk.GetArrayViewFromImage(img)
        except RuntimeError as exc:
            raise ImageError(f"{p}: cannot read image (unreadable or truncated file): "
                             f"{_first_line(exc)}") from None
    if img.GetDimension() != 3:
        raise ImageError(f"{p}: expected a 3-D image, got {img.GetDimension()}-D")
    if img.GetNumberOfComponentsPerPixel() != 1:
        raise ImageError(f"{p}: expected a scalar image, got {img.GetNumberOfComponentsPerPixel()} "
                         "components per voxel")
    return img


def write_image(img, path: str | os.PathLike, compress: bool = True) -> Path:
    """Write an image atomically (temporary file, then rename).

    Parameters
    ----------
    img : SimpleITK.Image
    path : path
        Destination; the format follows the suffix (``.nii.gz`` recommended).
    compress : bool
        Ask the writer to compress (gzip for NIfTI/NRRD/MHA).

    Returns
    -------
    pathlib.Path
        The destination path.
    """
    import SimpleITK as sitk

    path = Path(path)
    if _suffix(path) not in SUFFIXES:
        raise ImageError(f"{path}: cannot write format {_suffix(path)!r} (use one of {', '.join(SUFFIXES)})")
    if _suffix(path) in (".nhdr", ".mhd"):
        # Detached header + data file: write both under their final names in a temporary
        # folder, then move the data file(s) first and the header last.
        import shutil
        import tempfile

        path.parent.mkdir(parents=True, exist_ok=True)
        tmpdir = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
        try:
            sitk.WriteImage(img, str(tmpdir / path.name), compress)
            for f in sorted(tmpdir.iterdir(), key=lambda q: q.name == path.name):
                os.chmod(f, 0o644)
                os.replace(f, path.parent / f.name)
        finally:
            shutil.rmtree(tmpdir, ignore_errors=True)
        return path
    with atomic_path(path) as tmp:
        sitk.WriteImage(img, str(tmp), compress)
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; images are ordinary readable outputs
    return path


def geometry(img) -> dict:
    """Physical geometry of an image as plain lists (for reports).

    Returns
    -------
    dict
        ``size`` (3,) voxels (i, j, k); ``spacing`` (3,) mm; ``origin`` (3,) mm (LPS);
        ``direction`` (3, 3) row-major, columns are the i, j, k axis directions.
    """
    return {"size": list(img.GetSize()), "spacing": list(img.GetSpacing()),
            "origin": list(img.GetOrigin()),
            "direction": np.asarray(img.GetDirection()).reshape(3, 3).tolist()}


def index_to_physical_matrix(img) -> np.ndarray:
    """4x4 matrix mapping continuous voxel indices (i, j, k, 1) to LPS physical mm."""
    d = np.asarray(img.GetDirection()).reshape(3, 3)
    m = np.eye(4)
    m[:3, :3] = d * np.asarray(img.GetSpacing())[None, :]
    m[:3, 3] = img.GetOrigin()
    return m


def physical_bounds(img) -> np.ndarray:
    """Axis-aligned physical bounding box of the voxel centres, shape (2, 3) mm (min, max)."""
    size = np.asarray(img.GetSize()) - 1
    corners = np.array([[i, j, k, 1.0] for i in (0, size[0]) for j in (0, size[1]) for k in (0, size[2])])
    p = corners @ index_to_physical_matrix(img).T
    return np.stack([p[:, :3].min(0), p[:, :3].max(0)])

"""Stage entries of the imaging area: files in, files out (see docs/imaging.md).

``run_images``  CT + MR -> OUT/images/{ct.nii.gz, mr.nii.gz (MR in the CT grid), registration.json}
``run_segment`` OUT/images -> OUT/segment/{labels.nii.gz, segment_report.json}

Each writes into a temporary sibling folder and swaps it into place at the end, so a failure
leaves the previous results untouched.
"""
from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import Iterator

from kneeprep.imaging.params import ImagingParams, SegmentationParams


@contextlib.contextmanager
def staging_dir(out_dir: str | os.PathLike) -> Iterator[Path]:
    """Yield a fresh temporary folder next to ``out_dir``; on success replace ``out_dir`` by it
    (old contents removed), on failure delete it and leave ``out_dir`` as it was."""
    out = Path(out_dir)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent))
    try:
        yield tmp
        old = None
        if out.exists():
            old = out.with_name(f".{out.name}.old.{os.getpid()}")
            if old.exists():
                shutil.rmtree(old)
            os.replace(out, old)
        os.replace(tmp, out)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def run_images(ct_path, mr_path, params: ImagingParams | None, out_dir) -> dict:
    """Read CT and MR, register MR -> CT rigidly, resample the MR into the CT grid.

    Parameters
    ----------
    ct_path, mr_path : path
        DICOM folder or NIfTI/NRRD/MHA file each.
    params : ImagingParams, optional
    out_dir : path
        Written: ``ct.nii.gz`` (CT as read, the specimen frame), ``mr.nii.gz`` (MR resampled
        into the CT grid, float32), ``registration.json`` (both transform directions, metric,
        iterations, stop condition, image geometries).

    Returns
    -------
    dict
        The registration report (as written to registration.json) plus ``outputs``.
    """
    from kneeprep.imaging.io import geometry, read_image, write_image
    from kneeprep.imaging.register import register_rigid, resample_into
    from kneeprep.io_util import write_json_atomic

    from kneeprep.errors import ImageError

    params = params or ImagingParams()
    t0 = time.perf_counter()
    if ct_path is None:
        raise ImageError("images: a CT image is required (it defines the specimen frame)")
    ct = read_image(ct_path, params.ct_series_uid)
    if mr_path is not None:
        mr = read_image(mr_path, params.mr_series_uid)
        res = register_rigid(ct, mr, params.registration)
        mr_ct = resample_into(ct, mr, res.fixed_to_moving, params.mr_interpolation)
        report = res.to_json()
        report["mr"] = {"path": str(mr_path), **geometry(mr)}
        report["mr_resampled"] = {"interpolation": params.mr_interpolation, "grid": "ct"}
    else:  # CT only: no registration (cartilage/menisci must then come from user label maps)
        mr_ct = None
        report = {"mr_to_ct": None, "ct_to_mr": None, "note": "no MR image given"}
    report["ct"] = {"path": str(ct_path), **geometry(ct)}
    with staging_dir(out_dir) as tmp:
        write_image(ct, tmp / "ct.nii.gz")
        if mr_ct is not None:
            write_image(mr_ct, tmp / "mr.nii.gz")
        report["elapsed_total_s"] = time.perf_counter() - t0
        write_json_atomic(tmp / "registration.json", report)
    out = Path(out_dir)
    report["outputs"] = {k: str(out / k) for k in ("ct.nii.gz", "mr.nii.gz", "registration.json")
                         if (out / k).exists()}
    return report


def run_segment(images_dir, params: SegmentationParams | None, user_labels=None, seeds=None,
                out_dir=None) -> dict:
    """Segment bones (CT) and cartilage/menisci (MR in the CT grid), or take user label maps.

    Parameters
    ----------
    images_dir : path or None
        Output folder of :func:`run_images` (``ct.nii.gz``, ``mr.nii.gz``, ``registration.json``).
        None: every structure comes from ``user_labels``; the first map's grid is the output grid.
    params : SegmentationParams, optional
    user_labels : list, optional
        User label maps, each a dict (or object with attributes) ``path``, ``mapping``
        ``{structure: label value}`` and optional ``frame`` (``"ct"`` default: the map is in
        CT/specimen physical space; ``"mr"``: in the MR scanner space, mapped through the
        registration). Structures they give replace the automatic ones and are used as they are.
    seeds : dict or path, optional
        Bone seeds ``{bone: [[x, y, z], ...]}`` in CT physical mm (LPS), or a 3D Slicer markups
        file (``.mrk.json``) whose control points are labelled ``<bone>_seed``.
    out_dir : path
        Written: ``labels.nii.gz`` (uint8, CT grid) and ``segment_report.json``.

    Returns
    -------
    dict
        The segment report.
    """
    from kneeprep.imaging.segment import segment_all
    from kneeprep.io_util import write_json_atomic
    from kneeprep.imaging.io import write_image

    params = params or SegmentationParams()
    if out_dir is None:
        raise ValueError("run_segment: out_dir is required")
    labels, report = segment_all(None if images_dir is None else Path(images_dir), params,
                                 user_labels, seeds)
    with staging_dir(out_dir) as tmp:
        write_image(labels, tmp / "labels.nii.gz")
        write_json_atomic(tmp / "segment_report.json", report)
    report["outputs"] = {k: str(Path(out_dir) / k) for k in ("labels.nii.gz", "segment_report.json")}
    return report

"""Benchmark: CT bone segmentation + surface extraction on a full-size CT (512 x 512 x 200).

    python bench/bench_segment.py [--runs 3] [--surfaces kneeprep|mc] [--threads N]

The full-size CT is the sample specimen's CT (0.6 mm, 155 x 161 x 168) resampled onto a
512 x 512 x 200 grid over the same box (0.18 x 0.19 x 0.50 mm, linear interpolation) with fresh
10 HU Gaussian noise. One run = segment_ct (4 bones, seeds from the sample landmarks) +
label_to_surface for the 4 bones (kneeprep.geometry.surfaces; skimage marching cubes +
fast-simplification if that module is missing). Prints the median and all run times and the
peak memory (process peak RSS, and the tracemalloc peak of one extra traced run).
"""
from __future__ import annotations

import argparse
import resource
import statistics
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "sample_images" / "sample_knee"


def full_size_ct(shape_xyz=(512, 512, 200), seed=0):
    import SimpleITK as sitk

    from kneeprep.imaging.io import read_image

    ct = read_image(SAMPLE / "ct.nii.gz")
    ext = (np.asarray(ct.GetSize()) - 1) * np.asarray(ct.GetSpacing())
    sp = ext / (np.asarray(shape_xyz) - 1)
    ref = sitk.Image([int(v) for v in shape_xyz], sitk.sitkInt16)
    ref.SetSpacing(sp.tolist())
    ref.SetOrigin(ct.GetOrigin())
    ref.SetDirection(ct.GetDirection())
    big = sitk.Resample(sitk.Cast(ct, sitk.sitkFloat32), ref, sitk.Transform(), sitk.sitkLinear, 40.0, sitk.sitkFloat32)
    a = sitk.GetArrayFromImage(big)
    a += np.random.default_rng(seed).normal(0, 10, a.shape).astype(np.float32)
    out = sitk.GetImageFromArray(np.rint(a).astype(np.int16))
    out.CopyInformation(ref)
    return out


def _surface_fn(which="kneeprep"):
    try:
        if which != "kneeprep":
            raise ImportError
        from kneeprep.geometry.surfaces import label_to_surface
        return "kneeprep.geometry.surfaces.label_to_surface", lambda img, v: label_to_surface(img, v)
    except ImportError:  # plain marching cubes (cropped to the label) + 90 % decimation
        import fast_simplification
        import SimpleITK as sitk
        from skimage.measure import marching_cubes

        from scipy import ndimage as ndi

        def f(img, v):
            m = sitk.GetArrayViewFromImage(img) == v
            sl = tuple(slice(max(0, s.start - 1), s.stop + 1) for s in ndi.find_objects(m.astype(np.uint8))[0])
            verts, faces, _, _ = marching_cubes(np.pad(m[sl], 1).astype(np.float32), 0.5,
                                                spacing=img.GetSpacing()[::-1])
            return fast_simplification.simplify(verts.astype(np.float32), faces, 0.9)
        return "skimage marching_cubes + fast_simplification", f


def one_run(ct, seeds, surf):
    from kneeprep.imaging.segment import segment_ct
    from kneeprep.structures import BONES, DEFAULT_LABELS

    t0 = time.perf_counter()
    c0 = time.process_time()
    lab = segment_ct(ct, None, seeds)
    t1 = time.perf_counter()
    c1 = time.process_time()
    ntri = 0
    for b in BONES:
        s = surf(lab, DEFAULT_LABELS[b])
        ntri += len(s.faces) if hasattr(s, "faces") else len(s[1])
    t2 = time.perf_counter()
    c2 = time.process_time()
    one_run.cpu = (c1 - c0, c2 - c1)
    return t1 - t0, t2 - t1, ntri, lab


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--surfaces", choices=["kneeprep", "mc"], default="kneeprep",
                    help="kneeprep.geometry.surfaces.label_to_surface (smoothing, decimation, repair) "
                         "or plain marching cubes + fast-simplification")
    ap.add_argument("--threads", type=int, default=0, help="SimpleITK threads (0 = default)")
    args = ap.parse_args(argv)
    import SimpleITK as sitk

    from kneeprep.imaging.segment import read_seeds

    if args.threads:
        sitk.ProcessObject.SetGlobalDefaultNumberOfThreads(args.threads)
    ct = full_size_ct()
    seeds = read_seeds(SAMPLE / "landmarks.mrk.json")
    name, surf = _surface_fn(args.surfaces)
    print(f"CT {ct.GetSize()} voxels, spacing {np.round(ct.GetSpacing(), 3).tolist()} mm; surfaces: {name}")
    rows = []
    for r in range(args.runs):
        ts, tm, ntri, lab = one_run(ct, seeds, surf)
        rows.append((ts, tm, ts + tm))
        cs, cm = one_run.cpu
        print(f"  run {r + 1}: segment {ts:.2f} s + surfaces {tm:.2f} s = {ts + tm:.2f} s wall "
              f"(CPU time of this process: {cs:.2f} + {cm:.2f} s; {ntri} triangles)")
    med = [statistics.median(c) for c in zip(*rows)]
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    tracemalloc.start()
    one_run(ct, seeds, surf)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    arr = sitk.GetArrayViewFromImage(lab)
    vox = float(np.prod(ct.GetSpacing()))
    vols = {b: float((arr == v).sum() * vox) for b, v in (("femur", 5), ("tibia", 6), ("patella", 7), ("fibula", 8))}
    import os
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    print(f"median of {args.runs}: segment {med[0]:.2f} s, surfaces {med[1]:.2f} s, total {med[2]:.2f} s")
    print(f"peak RSS {rss:.0f} MB (whole process incl. the 105 MB CT); tracemalloc peak of one run {peak / 2**20:.0f} MB")
    print("bone volumes mm^3: " + ", ".join(f"{k} {v:.0f}" for k, v in vols.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())

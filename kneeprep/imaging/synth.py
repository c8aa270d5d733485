"""Synthesise CT-like and MR-like grey-level volumes from a knee label map.

Used to build the sample specimen (sample_images/sample_knee/generate.py) and the imaging
benchmark. The label map is the ground truth; images are made by

1. a tissue value map on the label grid (per label, bone split into cortex and cancellous
   bone by depth below the bone surface),
2. partial volume: each output voxel is the mean of ``factor**3`` sub-samples (nearest label
   voxel of each sub-sample centre),
3. for the MR only: a smooth multiplicative bias field and Rician noise; for the CT Gaussian
   noise; then rounding to integers (HU for CT, scanner-like counts for MR).

Tissue values are chosen to give the qualitative contrast of the two modalities (CT: cortical
bone very bright, cancellous bone bright, soft tissues ~ water; water-excitation 3-D T2 TrueFISP
MR: cartilage bright, muscle intermediate, meniscus and cortical bone very dark, fat-suppressed
marrow dark). They are illustrative, not measured. No synovial fluid, fat pad, ligaments or
skin are modelled (the label map has none), so these images are easier than real ones.
"""
from __future__ import annotations

import numpy as np

from kneeprep.structures import DEFAULT_LABELS as L

#: CT values (HU). Typical ranges: cortical bone ~1000-1900, cancellous 200-500, muscle and
#: cartilage ~40-100 HU.
CT_HU = {"soft_tissue": 40.0, "cartilage": 100.0, "meniscus": 90.0, "cortex": 1400.0,
         "cancellous": 300.0, "cancellous_texture_sd": 60.0, "noise_sd": 10.0}
#: Cortex thickness (mm): ``joint`` within 30 mm of the joint line, rising linearly to ``shaft``
#: at 60 mm from it.
CT_CORTEX_MM = {"joint": 1.0, "shaft": 2.5}

#: MR signal in relative units (muscle-like soft tissue 0.30, so intensity ratios are what matter)
#: and the counts per unit written to the uint8 file.
MR_SIGNAL = {"soft_tissue": 0.30, "cartilage": 0.60, "meniscus": 0.08, "marrow": 0.12,
             "cortex": 0.02, "noise_sd": 0.02, "bias_amplitude": 0.2, "counts_per_unit": 250.0}
MR_CORTEX_MM = 1.0

CARTILAGE_LABELS = (L["femoral_cartilage"], L["medial_tibial_cartilage"],
                    L["lateral_tibial_cartilage"], L["patellar_cartilage"])
MENISCUS_LABELS = (L["medial_meniscus"], L["lateral_meniscus"])
BONE_LABELS = (L["femur"], L["tibia"], L["patella"], L["fibula"])


def make_grid(origin, spacing, size, direction=None):
    """An empty SimpleITK image describing a grid (float32 zeros).

    Parameters
    ----------
    origin : (3,) mm; spacing : (3,) mm; size : (3,) int (i, j, k); direction : (9,) row-major.
    """
    import SimpleITK as sitk

    g = sitk.Image([int(s) for s in size], sitk.sitkUInt8)
    g.SetOrigin([float(v) for v in origin])
    g.SetSpacing([float(v) for v in spacing])
    g.SetDirection([float(v) for v in (direction if direction is not None else np.eye(3).ravel())])
    return g


def _supersampled(grid, factor: int):
    import SimpleITK as sitk

    sp = np.asarray(grid.GetSpacing())
    d = np.asarray(grid.GetDirection()).reshape(3, 3)
    sub = sp / factor
    origin = np.asarray(grid.GetOrigin()) - d @ (sp / 2 - sub / 2)
    ss = sitk.Image([int(s) * factor for s in grid.GetSize()], sitk.sitkUInt8)
    ss.SetSpacing(sub.tolist())
    ss.SetOrigin(origin.tolist())
    ss.SetDirection(grid.GetDirection())
    return ss


def _block_mean(a: np.ndarray, factor: int) -> np.ndarray:
    nz, ny, nx = (s // factor for s in a.shape)
    return a.reshape(nz, factor, ny, factor, nx, factor).mean(axis=(1, 3, 5), dtype=np.float64)


def partial_volume(value_img, grid, factor: int = 2, grid_to_value=None, default: float = 0.0,
                   slab: int = 16) -> np.ndarray:
    """Partial-volume sampling of a value map onto a grid.

    Parameters
    ----------
    value_img : SimpleITK.Image
        Values (float) on the source (label) grid, physical frame F.
    grid : SimpleITK.Image
        Target grid (only its geometry is used), physical frame G.
    factor : int
        Sub-samples per axis per target voxel.
    grid_to_value : (4, 4) ndarray, optional
        Maps target-grid physical points (G) to source physical points (F); identity if None.
    default : float
        Value of sub-samples outside the source.
    slab : int
        Target slices processed at a time (memory).

    Returns
    -------
    ndarray, shape (nk, nj, ni) float32 (SimpleITK array order z, y, x)
    """
    import SimpleITK as sitk

    t = sitk.AffineTransform(3)
    if grid_to_value is not None:
        m = np.asarray(grid_to_value, float)
        t.SetMatrix(m[:3, :3].ravel().tolist())
        t.SetTranslation(m[:3, 3].tolist())
    size = grid.GetSize()
    out = np.empty((size[2], size[1], size[0]), np.float32)
    for k0 in range(0, size[2], slab):
        k1 = min(size[2], k0 + slab)
        sub = make_grid(grid.TransformIndexToPhysicalPoint((0, 0, k0)), grid.GetSpacing(),
                        (size[0], size[1], k1 - k0), grid.GetDirection())
        ss = _supersampled(sub, factor)
        r = sitk.Resample(value_img, ss, t, sitk.sitkNearestNeighbor, default, sitk.sitkFloat32)
        out[k0:k1] = _block_mean(sitk.GetArrayViewFromImage(r), factor)
    return out


def label_fractions(label_img, grid, labels, factor: int = 2, grid_to_label=None) -> np.ndarray:
    """Volume fraction of each label in each voxel of ``grid``.

    Returns
    -------
    ndarray, shape (len(labels), nk, nj, ni) float32
    """
    import SimpleITK as sitk

    arr = sitk.GetArrayViewFromImage(label_img)
    out = []
    for lab in labels:
        ind = sitk.GetImageFromArray((arr == lab).astype(np.float32))
        ind.CopyInformation(label_img)
        out.append(partial_volume(ind, grid, factor, grid_to_label))
    return np.stack(out)


def majority_labels(label_img, grid, labels, factor: int = 3, grid_to_label=None,
                    slab: int = 8) -> np.ndarray:
    """Ground truth on another grid: the label covering the largest fraction of each voxel
    (``factor**3`` nearest-neighbour sub-samples per voxel; background 0 wins ties and wherever it
    covers more than any label; labels not in ``labels`` count as background).

    Returns
    -------
    ndarray, shape (nk, nj, ni) uint8
    """
    import SimpleITK as sitk

    t = sitk.AffineTransform(3)
    if grid_to_label is not None:
        m = np.asarray(grid_to_label, float)
        t.SetMatrix(m[:3, :3].ravel().tolist())
        t.SetTranslation(m[:3, 3].tolist())
    lut = np.zeros(256, np.uint8)
    labels = [int(v) for v in labels]
    lut[labels] = np.arange(1, len(labels) + 1)
    src = sitk.Cast(label_img, sitk.sitkUInt8)
    size = grid.GetSize()
    out = np.zeros((size[2], size[1], size[0]), np.uint8)
    vals = np.asarray([0] + labels, np.uint8)
    for k0 in range(0, size[2], slab):
        k1 = min(size[2], k0 + slab)
        sub = make_grid(grid.TransformIndexToPhysicalPoint((0, 0, k0)), grid.GetSpacing(),
                        (size[0], size[1], k1 - k0), grid.GetDirection())
        res = sitk.Resample(src, _supersampled(sub, factor), t, sitk.sitkNearestNeighbor, 0,
                            sitk.sitkUInt8)
        r = lut[sitk.GetArrayViewFromImage(res)]  # keep ``res`` alive while the view is used
        nz, ny, nx = (q // factor for q in r.shape)
        blocks = r.reshape(nz, factor, ny, factor, nx, factor)
        counts = np.stack([(blocks == q).sum(axis=(1, 3, 5), dtype=np.int16) for q in range(len(vals))])
        best = counts[1:].argmax(0) + 1
        win = np.take_along_axis(counts, best[None], 0)[0] > counts[0]
        out[k0:k1] = np.where(win, vals[best], 0)
    return out


def bone_depth_mm(label_arr: np.ndarray, spacing_xyz) -> np.ndarray:
    """Distance (mm) of each bone voxel to the nearest non-bone voxel (0 outside bone)."""
    from scipy import ndimage as ndi

    bone = np.isin(label_arr, BONE_LABELS)
    return ndi.distance_transform_edt(bone, sampling=tuple(np.asarray(spacing_xyz)[::-1])).astype(np.float32)


def _smooth_noise(shape, sd, sigma_vox, rng) -> np.ndarray:
    from scipy import ndimage as ndi

    n = ndi.gaussian_filter(rng.standard_normal(shape).astype(np.float32), sigma_vox)
    return (n * (sd / max(n.std(), 1e-12))).astype(np.float32)


def _physical_z(label_img) -> np.ndarray:
    """Physical z (LPS superior, mm) of every voxel of the label grid, array order."""
    size = label_img.GetSize()
    m = np.asarray(label_img.GetDirection()).reshape(3, 3) * np.asarray(label_img.GetSpacing())
    k, j, i = np.meshgrid(np.arange(size[2]), np.arange(size[1]), np.arange(size[0]), indexing="ij",
                          sparse=True)
    return (label_img.GetOrigin()[2] + m[2, 0] * i + m[2, 1] * j + m[2, 2] * k).astype(np.float32)


def ct_value_map(label_img, joint_z_mm: float, rng):
    """HU map on the label grid (SimpleITK float32 image)."""
    import SimpleITK as sitk

    a = sitk.GetArrayViewFromImage(label_img)
    depth = bone_depth_mm(a, label_img.GetSpacing())
    dz = np.abs(_physical_z(label_img) - joint_z_mm)
    frac = np.clip((dz - 30.0) / 30.0, 0.0, 1.0)
    cortex_t = CT_CORTEX_MM["joint"] + (CT_CORTEX_MM["shaft"] - CT_CORTEX_MM["joint"]) * frac
    v = np.full(a.shape, CT_HU["soft_tissue"], np.float32)
    v[np.isin(a, CARTILAGE_LABELS)] = CT_HU["cartilage"]
    v[np.isin(a, MENISCUS_LABELS)] = CT_HU["meniscus"]
    bone = depth > 0
    tex = _smooth_noise(a.shape, CT_HU["cancellous_texture_sd"], 1.5, rng)
    canc = CT_HU["cancellous"] + tex
    v[bone] = np.where(depth[bone] <= np.broadcast_to(cortex_t, a.shape)[bone], CT_HU["cortex"], canc[bone])
    img = sitk.GetImageFromArray(v)
    img.CopyInformation(label_img)
    return img


def mr_value_map(label_img):
    """Relative MR signal map on the label grid (SimpleITK float32 image)."""
    import SimpleITK as sitk

    a = sitk.GetArrayViewFromImage(label_img)
    depth = bone_depth_mm(a, label_img.GetSpacing())
    v = np.full(a.shape, MR_SIGNAL["soft_tissue"], np.float32)
    v[np.isin(a, CARTILAGE_LABELS)] = MR_SIGNAL["cartilage"]
    v[np.isin(a, MENISCUS_LABELS)] = MR_SIGNAL["meniscus"]
    bone = depth > 0
    v[bone] = np.where(depth[bone] <= MR_CORTEX_MM, MR_SIGNAL["cortex"], MR_SIGNAL["marrow"])
    img = sitk.GetImageFromArray(v)
    img.CopyInformation(label_img)
    return img


def synth_ct(label_img, grid, rng, joint_z_mm: float, factor: int = 2):
    """CT-like int16 HU image on ``grid`` (label map and grid in the same physical frame)."""
    import SimpleITK as sitk

    hu = partial_volume(ct_value_map(label_img, joint_z_mm, rng), grid, factor,
                        default=CT_HU["soft_tissue"])
    hu += rng.normal(0.0, CT_HU["noise_sd"], hu.shape).astype(np.float32)
    img = sitk.GetImageFromArray(np.clip(np.rint(hu), -1024, 3071).astype(np.int16))
    img.CopyInformation(grid)
    return img


def bias_field(grid, amplitude: float, rng) -> np.ndarray:
    """Smooth multiplicative field exp(quadratic polynomial of the normalised voxel position),
    scaled to span about 1 +- amplitude; array order (k, j, i)."""
    size = grid.GetSize()
    k, j, i = np.meshgrid(*(np.linspace(-1, 1, n, dtype=np.float32) for n in (size[2], size[1], size[0])),
                          indexing="ij", sparse=True)
    c = rng.uniform(-1, 1, 9)
    p = c[0] * i + c[1] * j + c[2] * k + c[3] * i * j + c[4] * j * k + c[5] * i * k \
        + c[6] * i * i + c[7] * j * j + c[8] * k * k
    p = np.broadcast_to(p, (size[2], size[1], size[0]))
    span = max(float(p.max() - p.min()), 1e-9)
    return np.exp((p - p.mean()) * (2 * np.log1p(amplitude) / span)).astype(np.float32)


def synth_mr(label_img, grid, mr_to_ct: np.ndarray, rng, factor: int = 2):
    """MR-like uint8 image (counts, 250 per relative unit; stored as 8 bits to keep files small) on ``grid`` (MR scanner frame); anatomy at MR point p is the label
    map at ``mr_to_ct @ p`` (label map in the CT frame)."""
    import SimpleITK as sitk

    s = partial_volume(mr_value_map(label_img), grid, factor, grid_to_value=mr_to_ct,
                       default=MR_SIGNAL["soft_tissue"])
    s *= bias_field(grid, MR_SIGNAL["bias_amplitude"], rng)
    sd = MR_SIGNAL["noise_sd"]
    s = np.sqrt((s + rng.normal(0, sd, s.shape).astype(np.float32)) ** 2
                + rng.normal(0, sd, s.shape).astype(np.float32) ** 2)
    img = sitk.GetImageFromArray(np.clip(np.rint(s * MR_SIGNAL["counts_per_unit"]), 0, 255).astype(np.uint8))
    img.CopyInformation(grid)
    return img


# --------------------------------------------------------------------------- sample specimen

#: Sample specimen settings (see sample_images/sample_knee/SOURCE.md).
SAMPLE = {
    "seed": 20151,
    "ct_spacing_mm": [0.6, 0.6, 0.6],
    "ct_box_mm": [[-124.0, -68.0, -45.0], [-32.0, 28.0, 55.0]],   # LPS, axial grid, identity direction
    "mr_spacing_mm": [0.5, 0.5, 0.7],                             # sagittal grid (label map's axes)
    "mr_box_ct_mm": [[-118.0, -62.0, -25.0], [-34.0, 22.0, 49.0]],  # CT-frame region the MR covers
    "misalignment_rot_deg_xyz": [3.0, -2.0, 4.0],                # MR -> CT, about the CT box centre
    "misalignment_translation_mm": [4.0, -3.0, 2.5],
    "joint_z_mm": -4.0,
    "supersampling": 3,   # odd: no exact 50/50 partial-volume ties between two tissues
}


def _box_grid(box, spacing, direction):
    """Grid with the given axis directions (columns of ``direction``) covering a physical box."""
    box = np.asarray(box, float)
    d = np.asarray(direction, float).reshape(3, 3)
    corners = np.array([[x, y, z] for x in box[:, 0] for y in box[:, 1] for z in box[:, 2]])
    return _points_grid(corners, spacing, d)


def _points_grid(points, spacing, d):
    c = points @ d          # coordinates along the grid axes
    lo, hi = c.min(0), c.max(0)
    size = np.ceil((hi - lo) / np.asarray(spacing)).astype(int) + 1
    return make_grid(d @ lo, spacing, size, d.ravel())


def knee_landmarks(label_img) -> dict[str, list[float]]:
    """Approximate landmarks (LPS mm) derived geometrically from a right-knee label map.

    Seeds are the deepest voxel of each bone. Epicondyles: most medial (+x) / lateral (-x) femur
    voxels within 40 mm of the distal end; shaft points: centroid of a 10 mm slab near the end
    of the sample CT field of view; plateau points: centroids of the medial/lateral tibial cartilage; patella:
    centroid, superior/inferior poles, most anterior (-y) point. Right knee assumed (lateral = -x).
    """
    import SimpleITK as sitk
    from scipy import ndimage as ndi

    a = sitk.GetArrayViewFromImage(label_img)
    m = np.asarray(label_img.GetDirection()).reshape(3, 3) * np.asarray(label_img.GetSpacing())
    o = np.asarray(label_img.GetOrigin())

    def phys(kji):
        return o + np.asarray(kji, float)[..., ::-1] @ m.T

    out: dict[str, list[float]] = {}
    pts = {}
    for name in BONES_ORDER:
        lab = L[name]
        mask = a == lab
        sl = ndi.find_objects(mask.astype(np.uint8))[0]
        depth = ndi.distance_transform_edt(np.pad(mask[sl], 1), sampling=tuple(label_img.GetSpacing()[::-1]))[1:-1, 1:-1, 1:-1]
        idx = np.unravel_index(np.argmax(depth), depth.shape)
        out[f"{name}_seed"] = phys([idx[q] + sl[q].start for q in range(3)]).tolist()
        pts[name] = phys(np.argwhere(mask))
    f, t, p = pts["femur"], pts["tibia"], pts["patella"]
    cond = f[f[:, 2] < f[:, 2].min() + 40.0]
    out["femur_medial_epicondyle"] = cond[np.argmax(cond[:, 0])].tolist()
    out["femur_lateral_epicondyle"] = cond[np.argmin(cond[:, 0])].tolist()
    out["femur_shaft"] = f[(f[:, 2] > 44.0) & (f[:, 2] < 52.0)].mean(0).tolist()
    out["tibia_shaft"] = t[(t[:, 2] > -42.0) & (t[:, 2] < -36.0)].mean(0).tolist()
    out["tibia_plateau_medial"] = phys(np.argwhere(a == L["medial_tibial_cartilage"])).mean(0).tolist()
    out["tibia_plateau_lateral"] = phys(np.argwhere(a == L["lateral_tibial_cartilage"])).mean(0).tolist()
    out["patella_centroid"] = p.mean(0).tolist()
    out["patella_superior_pole"] = p[np.argmax(p[:, 2])].tolist()
    out["patella_inferior_pole"] = p[np.argmin(p[:, 2])].tolist()
    out["patella_anterior"] = p[np.argmin(p[:, 1])].tolist()
    return out


BONES_ORDER = ("femur", "tibia", "patella", "fibula")


def write_markups(path, points: dict[str, list[float]], descriptions: dict[str, str] | None = None) -> None:
    """Write points as a 3D Slicer markups point list (.mrk.json, coordinateSystem LPS, mm)."""
    from kneeprep.io_util import write_json_atomic

    descriptions = descriptions or {}
    cps = [{"id": str(n + 1), "label": name, "description": descriptions.get(name, ""),
            "associatedNodeID": "", "position": [round(float(v), 4) for v in pos],
            "orientation": [-1.0, -0.0, -0.0, -0.0, -1.0, -0.0, 0.0, 0.0, 1.0],
            "selected": True, "locked": False, "visibility": True, "positionStatus": "defined"}
           for n, (name, pos) in enumerate(points.items())]
    doc = {"@schema": "https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/"
                      "Markups/Resources/Schema/markups-schema-v1.0.3.json#",
           "markups": [{"type": "Fiducial", "coordinateSystem": "LPS", "coordinateUnits": "mm",
                        "locked": False, "fixedNumberOfControlPoints": False, "labelFormat": "%N-%d",
                        "lastUsedControlPointNumber": len(cps), "controlPoints": cps,
                        "measurements": []}]}
    write_json_atomic(path, doc)


def read_markups(path) -> dict[str, np.ndarray]:
    """Control points of a 3D Slicer markups file as ``{label: (3,) LPS mm}`` (RAS files are
    converted: x, y negated). Raises ImageError on a malformed file."""
    import json

    from kneeprep.errors import ImageError

    try:
        doc = json.loads(open(path).read())
        out = {}
        for mk in doc["markups"]:
            cs = mk.get("coordinateSystem", "LPS").upper()
            if cs not in ("LPS", "RAS"):
                raise ImageError(f"{path}: unknown coordinateSystem {cs!r} (expected LPS or RAS)")
            for cp in mk.get("controlPoints", []):
                p = np.asarray(cp["position"], float)
                if cs == "RAS":
                    p = p * np.array([-1.0, -1.0, 1.0])
                out[cp["label"]] = p
        return out
    except (OSError, ValueError, KeyError, TypeError) as exc:
        if isinstance(exc, ImageError):
            raise
        raise ImageError(f"{path}: not a readable 3D Slicer markups file ({exc})") from None


def build_sample(label_path, out_dir, settings: dict | None = None) -> dict:
    """Build the sample specimen files from a knee label map.

    Writes ``ct.nii.gz`` (int16 HU, axial), ``mr.nii.gz`` (uint8, sagittal, misaligned),
    ``landmarks.mrk.json`` and ``truth.json`` into ``out_dir``. Returns the truth dict.
    """
    from pathlib import Path

    from kneeprep.imaging.io import geometry, read_image, write_image
    from kneeprep.imaging.register import rigid_matrix
    from kneeprep.io_util import write_json_atomic

    s = dict(SAMPLE, **(settings or {}))
    out = Path(out_dir)
    rng = np.random.default_rng(s["seed"])
    lab = read_image(label_path)
    ct_grid = _box_grid(s["ct_box_mm"], s["ct_spacing_mm"], np.eye(3))
    box = np.asarray(s["ct_box_mm"])
    center = box.mean(0)
    mr_to_ct = rigid_matrix(s["misalignment_rot_deg_xyz"], s["misalignment_translation_mm"], center)
    ct_to_mr = np.linalg.inv(mr_to_ct)
    mbox = np.asarray(s["mr_box_ct_mm"])
    corners = np.array([[x, y, z, 1.0] for x in mbox[:, 0] for y in mbox[:, 1] for z in mbox[:, 2]])
    mr_grid = _points_grid((corners @ ct_to_mr.T)[:, :3], s["mr_spacing_mm"],
                           np.asarray(lab.GetDirection()).reshape(3, 3))
    ct = synth_ct(lab, ct_grid, rng, s["joint_z_mm"], s["supersampling"])
    mr = synth_mr(lab, mr_grid, mr_to_ct, rng, s["supersampling"])
    write_image(ct, out / "ct.nii.gz")
    write_image(mr, out / "mr.nii.gz")
    lms = knee_landmarks(lab)
    write_markups(out / "landmarks.mrk.json", lms, {
        k: ("bone seed: deepest voxel of the bone in the label map" if k.endswith("_seed")
            else "approximate, derived geometrically from the label map (not digitized)") for k in lms})
    truth = {
        "description": "Known rigid misalignment of the synthetic MR: mr_to_ct maps MR physical "
                       "points (LPS mm) into the CT/specimen frame, p_ct = M [p_mr, 1]; the MR voxel "
                       "at p_mr shows the label-map anatomy at mr_to_ct(p_mr).",
        "mr_to_ct": mr_to_ct.tolist(), "ct_to_mr": ct_to_mr.tolist(),
        "rotation_deg_xyz": s["misalignment_rot_deg_xyz"], "rotation_order": "R = Rz Ry Rx",
        "translation_mm": s["misalignment_translation_mm"], "rotation_center_mm": center.tolist(),
        "label_map": Path(label_path).name, "settings": s,
        "ct_hu": CT_HU, "ct_cortex_mm": CT_CORTEX_MM, "mr_signal": MR_SIGNAL, "mr_cortex_mm": MR_CORTEX_MM,
        "ct_geometry": geometry(ct), "mr_geometry": geometry(mr), "labels": dict(L),
    }
    write_json_atomic(out / "truth.json", truth)
    return truth

"""Segmentation: CT -> bones; MR (resampled into the CT grid) -> cartilage and menisci.

CT (:func:`segment_ct`): a HU threshold (cancellous + cortical bone), hole filling (background
not connected to the image border becomes bone), a one-voxel boundary trim at the bone-surface
HU (undoes the partial-volume halo of the low threshold), 6-connected components, and bone
identity from seed points: a component holding the seeds of one bone is that bone; a component
holding seeds of several bones (touching bones) is split by a seeded watershed on the distance
map; components without seeds are dropped.

MR (:func:`segment_mr`): N4 bias correction, intensities relative to the soft-tissue mode,
cartilage = voxels in the cartilage intensity window within ``band_mm`` of a bone surface,
assigned to the nearest bone (femur, tibia, patella) and kept only where connected to that
bone's surface; tibial cartilage split medial/lateral by 2-means along the medio-lateral axis
(the fibula marks the lateral side). Menisci = dark voxels (not bone) within reach of both femur
and tibia, next to cartilage, split medial/lateral the same way. See docs/imaging.md for the
limits of this semi-automatic method.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from kneeprep.errors import ImageError
from kneeprep.imaging.params import CTSegParams, MRSegParams, SegmentationParams
from kneeprep.structures import BONES, CARTILAGES, DEFAULT_LABELS, MENISCI, STRUCTURES

L = DEFAULT_LABELS


def _arr(img) -> np.ndarray:
    import SimpleITK as sitk

    return sitk.GetArrayFromImage(img)


def _like(arr: np.ndarray, ref, dtype=np.uint8):
    import SimpleITK as sitk

    out = sitk.GetImageFromArray(np.ascontiguousarray(arr.astype(dtype)))
    out.CopyInformation(ref)
    return out


def _sampling(img) -> tuple:
    return tuple(img.GetSpacing()[::-1])


def _ball(radius_mm: float, spacing_kji) -> np.ndarray:
    r = [max(0, int(radius_mm / s)) for s in spacing_kji]
    g = np.ogrid[tuple(slice(-q, q + 1) for q in r)]
    return sum((gi * s / max(radius_mm, 1e-9)) ** 2 for gi, s in zip(g, spacing_kji)) <= 1.0


def _fill_holes(mask: np.ndarray) -> np.ndarray:
    """Background components not touching the array border become foreground."""
    from scipy import ndimage as ndi

    lab, n = ndi.label(~mask)
    border = np.unique(np.concatenate([lab[0].ravel(), lab[-1].ravel(), lab[:, 0].ravel(),
                                       lab[:, -1].ravel(), lab[:, :, 0].ravel(), lab[:, :, -1].ravel()]))
    keep_bg = np.zeros(n + 1, bool)
    keep_bg[border] = True
    keep_bg[0] = False
    return mask | ~keep_bg[lab] & (lab > 0)


def _eroded6(mask: np.ndarray) -> np.ndarray:
    """6-neighbour binary erosion by array shifts (much faster than scipy's on large volumes);
    the array border counts as inside (a field-of-view face is not a bone surface)."""
    e = mask.copy()
    for ax in range(3):
        n = mask.shape[ax]
        lo = [slice(None)] * 3
        hi = [slice(None)] * 3
        lo[ax], hi[ax] = slice(0, n - 1), slice(1, n)
        e[tuple(lo)] &= mask[tuple(hi)]
        e[tuple(hi)] &= mask[tuple(lo)]
    return e


def _split_touching(sub: np.ndarray, markers: np.ndarray, spacing_kji, target_mm: float = 0.6) -> np.ndarray:
    """Seeded watershed on the negative distance map of ``sub`` (bool), computed on a grid
    coarsened to about ``target_mm`` (block "any"), then mapped back to full resolution.
    ``markers``: int32 seed labels (0 elsewhere). Returns int32 labels on ``sub``'s grid."""
    from scipy import ndimage as ndi
    from skimage.segmentation import watershed

    f = [max(1, int(round(target_mm / s))) for s in spacing_kji]
    if f == [1, 1, 1]:
        dist = ndi.distance_transform_edt(sub, sampling=spacing_kji)
        return watershed(-dist, markers, mask=sub)
    pad = [(0, (-n) % q) for n, q in zip(sub.shape, f)]
    sp = np.pad(sub, pad)
    shp = [n // q for n, q in zip(sp.shape, f)]
    coarse = sp.reshape(shp[0], f[0], shp[1], f[1], shp[2], f[2]).any(axis=(1, 3, 5))
    cm = np.zeros(shp, np.int32)
    for q in np.argwhere(markers):
        cm[tuple(q // f)] = markers[tuple(q)]
    dist = ndi.distance_transform_edt(coarse, sampling=[s * q for s, q in zip(spacing_kji, f)])
    ws = watershed(-dist, cm, mask=coarse)
    full = np.repeat(np.repeat(np.repeat(ws, f[0], 0), f[1], 1), f[2], 2)
    full = full[:sub.shape[0], :sub.shape[1], :sub.shape[2]]
    return np.where(sub, full, 0)


def estimate_surface_hu(ct_arr: np.ndarray, bone_min_hu: float) -> tuple[float, float, float]:
    """(soft-tissue HU, cortical HU, surface HU): median of voxels in (-200, bone_min_hu), 95th
    percentile of voxels above bone_min_hu, and their midpoint."""
    sub = ct_arr[::2, ::2, ::2]
    soft = sub[(sub > -200) & (sub < bone_min_hu)]
    hard = sub[sub >= bone_min_hu]
    if soft.size == 0 or hard.size == 0:
        raise ImageError(f"CT: no voxels above {bone_min_hu} HU or no soft tissue: is this a CT in HU?")
    s, c = float(np.median(soft)), float(np.percentile(hard, 95))
    return s, c, 0.5 * (s + c)


def seeds_to_indices(seeds: dict, img, mask: np.ndarray | None = None, snap_mm: float = 5.0) -> dict:
    """Seeds ``{bone: [[x, y, z], ...]}`` (LPS mm) -> ``{bone: [(k, j, i), ...]}`` array indices.
    A seed outside ``mask`` snaps to the nearest mask voxel within ``snap_mm``; else ImageError."""
    from scipy import ndimage as ndi

    size = img.GetSize()
    out: dict[str, list] = {}
    near = None
    for bone, pts in seeds.items():
        pts = np.atleast_2d(np.asarray(pts, float))
        for p in pts:
            i, j, k = img.TransformPhysicalPointToIndex(tuple(float(v) for v in p))
            if not (0 <= i < size[0] and 0 <= j < size[1] and 0 <= k < size[2]):
                raise ImageError(f"seed {bone} at {np.round(p, 2).tolist()} mm lies outside the CT image")
            if mask is not None and not mask[k, j, i]:
                if near is None:
                    d, near = ndi.distance_transform_edt(~mask, sampling=_sampling(img), return_indices=True)
                    near = (d, near)
                d, ind = near
                if d[k, j, i] > snap_mm:
                    raise ImageError(f"seed {bone} at {np.round(p, 2).tolist()} mm is {d[k, j, i]:.1f} mm "
                                     f"from any bone voxel (limit {snap_mm} mm): wrong seed or threshold?")
                k, j, i = ind[:, k, j, i]
            out.setdefault(bone, []).append((int(k), int(j), int(i)))
    return out


def segment_ct(ct, params: CTSegParams | SegmentationParams | None = None, seeds: dict | None = None,
               report: dict | None = None):
    """Segment femur, tibia, patella and fibula from a CT image.

    Parameters
    ----------
    ct : SimpleITK.Image
        CT in HU.
    params : CTSegParams (or SegmentationParams, whose ``.ct`` is used)
    seeds : dict
        ``{bone: [[x, y, z], ...]}`` seed points inside each bone, LPS mm (e.g. from the
        landmarks file). Bones: kneeprep.structures.BONES; all four are required.
    report : dict, optional
        Filled with the thresholds used and dropped components.

    Returns
    -------
    SimpleITK.Image
        uint8 labels on the CT grid (DEFAULT_LABELS values of the bones, 0 elsewhere).

    Raises
    ------
    ImageError
        Missing seeds, seed outside the image/bone, a bone that comes out empty.
    """
    from scipy import ndimage as ndi

    if isinstance(params, SegmentationParams):
        params = params.ct
    params = params or CTSegParams()
    report = report if report is not None else {}
    missing = [b for b in BONES if not seeds or b not in seeds or len(np.atleast_2d(seeds[b])) == 0]
    if missing:
        raise ImageError(f"CT segmentation needs seed points for {', '.join(missing)} "
                         "(landmarks '<bone>_seed' in the landmarks file)")
    a = _arr(ct).astype(np.float32)
    soft, cortex, surf = estimate_surface_hu(a, params.bone_min_hu)
    if params.surface_hu is not None:
        surf = float(params.surface_hu)
    mask = a > params.bone_min_hu
    if params.closing_mm > 0:
        mask = ndi.binary_closing(mask, _ball(params.closing_mm, _sampling(ct)))
    mask = _fill_holes(mask)
    shell = mask & ~_eroded6(mask)
    mask &= ~(shell & (a < surf))
    del shell
    comp, ncomp = ndi.label(mask)
    idx = seeds_to_indices(seeds, ct, mask)
    out = np.zeros(a.shape, np.uint8)
    owners: dict[int, list[str]] = {}
    for bone, pts in idx.items():
        for p in pts:
            c = int(comp[p])
            if bone not in owners.setdefault(c, []):
                owners[c].append(bone)
    objs = ndi.find_objects(comp)
    vox = float(np.prod(ct.GetSpacing()))
    for c, bones in owners.items():
        sl = objs[c - 1]
        sub = comp[sl] == c
        if len(bones) == 1:
            out[sl][sub] = L[bones[0]]
            continue
        markers = np.zeros(sub.shape, np.int32)
        for n, b in enumerate(bones, 1):
            for p in idx[b]:
                q = tuple(p[d] - sl[d].start for d in range(3))
                markers[q] = n
        ws = _split_touching(sub, markers, _sampling(ct))
        for n, b in enumerate(bones, 1):
            out[sl][ws == n] = L[b]
        report.setdefault("watershed_split", []).append(bones)
    sizes = np.bincount(comp.ravel(), minlength=ncomp + 1)
    dropped = [int(c) for c in range(1, ncomp + 1) if c not in owners]
    report.update({"bone_min_hu": params.bone_min_hu, "soft_tissue_hu": soft, "cortex_hu": cortex,
                   "surface_hu": surf, "components": int(ncomp),
                   "dropped_components": len(dropped),
                   "dropped_volume_mm3": float(sizes[dropped].sum() * vox) if dropped else 0.0})
    for b in BONES:
        if not (out == L[b]).any():
            raise ImageError(f"CT segmentation: {b} came out empty")
    return _like(out, ct)


def _n4(img, valid: np.ndarray, shrink: int):
    """N4 bias correction fitted on a shrunk image; returns the corrected float array."""
    import SimpleITK as sitk

    f = sitk.Cast(img, sitk.sitkFloat32)
    f = sitk.Maximum(f, 1e-3)
    mask = _like(valid, img)
    small = sitk.Shrink(f, [shrink] * 3)
    small_mask = sitk.Shrink(mask, [shrink] * 3)
    n4 = sitk.N4BiasFieldCorrectionImageFilter()
    n4.SetMaximumNumberOfIterations([50, 50, 30])
    n4.Execute(small, small_mask)
    logb = n4.GetLogBiasFieldAsImage(f)
    return _arr(f) / np.exp(_arr(logb)).astype(np.float32)


def _mode(values: np.ndarray) -> float:
    from scipy import ndimage as ndi

    hi = np.percentile(values, 99.5)
    h, e = np.histogram(values, bins=256, range=(0, hi))
    h = ndi.gaussian_filter1d(h.astype(float), 2)
    k = int(np.argmax(h))
    return float(0.5 * (e[k] + e[k + 1]))


def _two_means_split(s: np.ndarray) -> float:
    """Threshold of a 1-D 2-means clustering of ``s``."""
    t = 0.5 * (s.min() + s.max())
    for _ in range(50):
        lo, hi = s[s <= t], s[s > t]
        if lo.size == 0 or hi.size == 0:
            break
        t_new = 0.5 * (lo.mean() + hi.mean())
        if abs(t_new - t) < 1e-6:
            break
        t = t_new
    return float(t)


def _keep_touching(mask: np.ndarray, touch: np.ndarray, min_vox: int) -> np.ndarray:
    """Keep 6-connected components of ``mask`` that overlap ``touch`` and have >= min_vox voxels."""
    from scipy import ndimage as ndi

    lab, n = ndi.label(mask)
    if n == 0:
        return mask
    sizes = np.bincount(lab.ravel(), minlength=n + 1)
    hit = np.zeros(n + 1, bool)
    hit[np.unique(lab[touch & mask])] = True
    ok = hit & (sizes >= min_vox)
    ok[0] = False
    return ok[lab]


def ml_axis(bone_arr: np.ndarray, img, tibial_cartilage: np.ndarray | None = None
            ) -> tuple[np.ndarray, np.ndarray]:
    """(centre (3,) LPS mm, unit lateral direction (3,)).

    The medio-lateral axis is the widest principal direction of the tibial cartilage (the two
    plateaus lie side by side) taken perpendicular to the limb's long axis (tibia centroid to
    femur centroid); it is signed to point towards the fibula (lateral). Without cartilage the
    tibia-to-fibula direction is used. The centre is the cartilage centroid (else the tibia's).
    """
    m = np.asarray(img.GetDirection()).reshape(3, 3) * np.asarray(img.GetSpacing())
    o = np.asarray(img.GetOrigin())
    tib = o + np.argwhere(bone_arr == L["tibia"])[::7, ::-1] @ m.T
    fib = o + np.argwhere(bone_arr == L["fibula"])[::7, ::-1] @ m.T
    if len(tib) == 0 or len(fib) == 0:
        raise ImageError("MR segmentation needs tibia and fibula labels to find the medial/lateral sides")
    fem = o + np.argwhere(bone_arr == L["femur"])[::7, ::-1] @ m.T
    if len(fem) == 0:
        raise ImageError("MR segmentation needs the femur label")
    c = tib.mean(0)
    axis = fem.mean(0) - c          # long axis of the limb (the field of view may be short)
    axis /= np.linalg.norm(axis)
    u = fib.mean(0) - c
    if tibial_cartilage is not None and tibial_cartilage.sum() > 10:
        pc = o + np.argwhere(tibial_cartilage)[:, ::-1] @ m.T
        c = pc.mean(0)
        q = pc - c
        q -= np.outer(q @ axis, axis)
        w2, v2 = np.linalg.eigh(np.cov(q.T))
        u = v2[:, -1] * np.sign(v2[:, -1] @ (fib.mean(0) - c))
    u = u - axis * (u @ axis)
    return c, u / np.linalg.norm(u)


def segment_mr(mr_in_ct, bone_labels, params: MRSegParams | SegmentationParams | None = None,
               report: dict | None = None):
    """Segment cartilage and menisci from an MR resampled into the CT grid.

    Parameters
    ----------
    mr_in_ct : SimpleITK.Image
        MR on the CT grid (0 outside the MR field of view).
    bone_labels : SimpleITK.Image
        Bone labels on the same grid (DEFAULT_LABELS values; femur, tibia, patella and fibula
        needed).
    params : MRSegParams (or SegmentationParams, whose ``.mr`` is used)
    report : dict, optional
        Filled with the soft-tissue reference, split threshold etc.

    Returns
    -------
    SimpleITK.Image
        uint8 labels: the input bones plus the four cartilages and two menisci.

    Raises
    ------
    ImageError
        Grids differ, a bone label is missing, a structure comes out empty.
    """
    from scipy import ndimage as ndi

    if isinstance(params, SegmentationParams):
        params = params.mr
    params = params or MRSegParams()
    report = report if report is not None else {}
    if mr_in_ct.GetSize() != bone_labels.GetSize() or not np.allclose(mr_in_ct.GetOrigin(), bone_labels.GetOrigin(), atol=1e-3):
        raise ImageError("MR segmentation: MR and bone labels are not on the same grid "
                         "(resample the MR into the CT grid first)")
    b = _arr(bone_labels).astype(np.uint8)
    m = _arr(mr_in_ct).astype(np.float32)
    sp = _sampling(mr_in_ct)
    vox = float(np.prod(sp))
    bone = np.isin(b, [L[x] for x in BONES])
    zero, nz = ndi.label(m <= 0)
    zs = np.bincount(zero.ravel(), minlength=nz + 1)
    big = zs >= 1000
    big[0] = False
    valid = ~big[zero]
    del zero
    if params.bias_correction:
        m = _n4(mr_in_ct, valid & ~bone, params.bias_shrink)
    ref = _mode(m[valid & ~bone & (m > 0)])
    r = m / ref
    report.update({"soft_tissue_reference": ref, "bias_correction": params.bias_correction})

    d = {}
    for name in ("femur", "tibia", "patella"):
        if not (b == L[name]).any():
            raise ImageError(f"MR segmentation needs the {name} label")
        d[name] = ndi.distance_transform_edt(b != L[name], sampling=sp).astype(np.float32)
    dmin = np.minimum(np.minimum(d["femur"], d["tibia"]), d["patella"])
    near = np.argmin(np.stack([d["femur"], d["tibia"], d["patella"]]), axis=0)
    lo, hi = params.cartilage_range
    cart = valid & ~bone & (r >= lo) & (r <= hi) & (dmin <= params.band_mm)
    edge = (valid & ~bone & (r >= params.cartilage_bone_edge_min) & (r < lo)
            & (dmin <= 1.01 * max(sp)) & ndi.binary_dilation(cart))
    cart |= edge
    report["cartilage_bone_edge_voxels"] = int(edge.sum())
    min_vox = max(1, int(params.min_component_mm3 / vox))
    touch = 1.01 * max(sp)
    out = b.copy()
    c_tib = None
    for n, name in enumerate(("femur", "tibia", "patella")):
        cb = _keep_touching(cart & (near == n), d[name] <= touch, min_vox)
        if name == "femur":
            out[cb] = L["femoral_cartilage"]
        elif name == "patella":
            out[cb] = L["patellar_cartilage"]
        else:
            c_tib = cb
    centre, lat = ml_axis(b, mr_in_ct, c_tib)
    mm = np.asarray(mr_in_ct.GetDirection()).reshape(3, 3) * np.asarray(mr_in_ct.GetSpacing())
    o = np.asarray(mr_in_ct.GetOrigin())

    def side(mask):
        kji = np.argwhere(mask)
        return kji, (o + kji[:, ::-1] @ mm.T - centre) @ lat

    kji, s = side(c_tib)
    if len(s) < 2:
        raise ImageError("MR segmentation: tibial cartilage came out empty")
    t = _two_means_split(s)
    lat_mask = s > t
    out[tuple(kji[lat_mask].T)] = L["lateral_tibial_cartilage"]
    out[tuple(kji[~lat_mask].T)] = L["medial_tibial_cartilage"]
    report["tibial_split_mm"] = t

    soft_cart = np.isin(out, [L[x] for x in CARTILAGES])
    men = (valid & ~bone & ~soft_cart & (r < params.meniscus_max)
           & (d["femur"] <= params.meniscus_reach_mm) & (d["tibia"] <= params.meniscus_reach_mm)
           & (dmin > 0.8 * max(sp)))
    men = _keep_touching(men, ndi.binary_dilation(soft_cart), min_vox)
    edge = (valid & ~bone & ~soft_cart & ~men & (r < params.meniscus_cartilage_edge_max)
            & ndi.binary_dilation(men) & ndi.binary_dilation(soft_cart))
    men |= edge
    report["meniscus_cartilage_edge_voxels"] = int(edge.sum())
    kji, s = side(men)
    for name, sel in (("lateral_meniscus", s > t), ("medial_meniscus", s <= t)):
        piece = np.zeros(m.shape, bool)
        piece[tuple(kji[sel].T)] = True
        lab, n = ndi.label(piece)
        if n:
            sizes = np.bincount(lab.ravel())
            sizes[0] = 0
            piece = lab == int(np.argmax(sizes))
        out[piece] = L[name]
    for name in CARTILAGES + MENISCI:
        if not (out == L[name]).any():
            raise ImageError(f"MR segmentation: {name} came out empty")
    return _like(out, mr_in_ct)


# --------------------------------------------------------------------------- user label maps


def _get(obj, key, default=None):
    return obj.get(key, default) if isinstance(obj, dict) else getattr(obj, key, default)


def load_user_labels(entry, ct, mr_to_ct: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Read one user label map and return ``{structure: bool mask on the CT grid}``.

    ``entry`` has ``path``, ``mapping`` ``{structure: label value}`` and optional ``frame``
    (``"ct"``: the map's physical space is the CT/specimen frame; ``"mr"``: the MR scanner space,
    mapped with ``mr_to_ct``). The map is resampled with nearest-neighbour interpolation only if
    its grid differs from the CT grid; voxels are otherwise used as they are.
    """
    import SimpleITK as sitk

    from kneeprep.imaging.io import read_image
    from kneeprep.imaging.register import resample_into

    path = Path(_get(entry, "path"))
    mapping = dict(_get(entry, "mapping") or {})
    frame = _get(entry, "frame", "ct") or "ct"
    if not mapping:
        raise ImageError(f"{path}: user label map has an empty mapping (expected {{structure: label}})")
    unknown = [s for s in mapping if s not in STRUCTURES]
    if unknown:
        raise ImageError(f"{path}: mapping names unknown structure(s) {unknown}; known: {', '.join(STRUCTURES)}")
    img = read_image(path)
    arr = sitk.GetArrayViewFromImage(img)
    if not np.issubdtype(arr.dtype, np.integer):
        if not np.all(np.mod(arr, 1) == 0):
            raise ImageError(f"{path}: a label map must hold integer labels, found fractional values")
    present = set(np.unique(arr).astype(int).tolist())
    absent = {s: int(v) for s, v in mapping.items() if int(v) not in present}
    if absent:
        raise ImageError(f"{path}: labels of the mapping not found in the label map: "
                         + ", ".join(f"{s}={v}" for s, v in absent.items())
                         + f"; labels present: {sorted(present - {0})}")
    same = (img.GetSize() == ct.GetSize() and np.allclose(img.GetOrigin(), ct.GetOrigin(), atol=1e-3)
            and np.allclose(img.GetSpacing(), ct.GetSpacing(), atol=1e-5)
            and np.allclose(img.GetDirection(), ct.GetDirection(), atol=1e-5) and frame == "ct")
    if not same:
        if frame == "mr":
            if mr_to_ct is None:
                raise ImageError(f"{path}: frame 'mr' needs the registration (mr_to_ct)")
            ftm = np.linalg.inv(np.asarray(mr_to_ct))
        elif frame == "ct":
            ftm = np.eye(4)
        else:
            raise ImageError(f"{path}: frame must be 'ct' or 'mr', got {frame!r}")
        img = resample_into(ct, img, ftm, "nearest")
        arr = sitk.GetArrayViewFromImage(img)
    out = {s: np.asarray(arr == int(v)) for s, v in mapping.items()}
    for s, msk in out.items():
        if not msk.any():
            raise ImageError(f"{path}: {s} (label {mapping[s]}) has no voxels inside the CT grid")
    return out


def read_seeds(seeds) -> dict:
    """Seeds as ``{bone: (n, 3) LPS mm}`` from a dict or a landmarks file whose points are
    labelled ``<bone>_seed``, ``<bone>_seed_2``, ... (3D Slicer ``.mrk.json`` read here; other
    formats (.fcsv, CSV) through kneeprep.model.landmarks.read_landmarks)."""
    if seeds is None:
        return {}
    if isinstance(seeds, (str, Path)):
        path = Path(seeds)
        if not path.exists():
            raise ImageError(f"{path}: landmarks file not found")
        if path.name.lower().endswith(".mrk.json"):
            from kneeprep.imaging.synth import read_markups

            pts = read_markups(path)
        else:
            from kneeprep.model.landmarks import read_landmarks

            pts = read_landmarks(path).points
        out: dict[str, list] = {}
        for label, p in pts.items():
            for bone in BONES:
                if label == f"{bone}_seed" or label.startswith(f"{bone}_seed_"):
                    out.setdefault(bone, []).append(np.asarray(p, float))
        return {k: np.asarray(v) for k, v in out.items()}
    return {k: np.atleast_2d(np.asarray(v, float)) for k, v in dict(seeds).items()}


def segment_all(images_dir: Path, params: SegmentationParams, user_labels=None, seeds=None):
    """Run the segment stage in memory: returns (label image on the CT grid, report dict)."""
    import time

    from kneeprep.imaging.io import read_image

    t0 = time.perf_counter()
    if images_dir is None:
        # labels-only specimen: every structure must come from user maps; the first map's grid
        # is the reference grid (its physical space is the specimen frame).
        if not user_labels:
            raise ImageError("segment: no images and no user label maps")
        ct = read_image(_get(user_labels[0], "path"))
        mr_to_ct = None
    else:
        images_dir = Path(images_dir)
        ct = read_image(images_dir / "ct.nii.gz")
        reg_path = images_dir / "registration.json"
        mr_to_ct = None
        if reg_path.exists():
            reg = json.loads(reg_path.read_text())
            if reg.get("mr_to_ct"):
                mr_to_ct = np.asarray(reg["mr_to_ct"]["matrix"])
    user: dict[str, tuple[np.ndarray, str]] = {}
    for entry in user_labels or []:
        for s, msk in load_user_labels(entry, ct, mr_to_ct).items():
            user[s] = (msk, f"user:{_get(entry, 'path')}")
    report: dict = {"ct": {}, "mr": {}}
    method = {}
    if all(b in user for b in BONES):
        lab = np.zeros(_arr(ct).shape, np.uint8)
    elif images_dir is None:
        missing = [b for b in BONES if b not in user]
        raise ImageError(f"segment: no CT image, and the user label maps lack {', '.join(missing)}")
    else:
        lab = _arr(segment_ct(ct, params.ct, read_seeds(seeds), report["ct"]))
        for b in BONES:
            method[b] = "ct: threshold + fill + boundary trim + seeded components/watershed"
    for b in BONES:
        if b in user:
            lab[lab == L[b]] = 0
            lab[user[b][0]] = L[b]
            method[b] = user[b][1]
    soft = CARTILAGES + MENISCI
    if not all(s in user for s in soft):
        missing = [s for s in soft if s not in user]
        if images_dir is None or not (images_dir / "mr.nii.gz").exists():
            raise ImageError(f"segment: no MR image, and the user label maps lack {', '.join(missing)}")
        mr = read_image(images_dir / "mr.nii.gz")
        lab = _arr(segment_mr(mr, _like(lab, ct), params.mr, report["mr"]))
        for s in soft:
            method[s] = "mr: N4 + intensity classes in a band next to bone, nearest bone, ML 2-means"
    for s in soft:
        if s in user:
            lab[lab == L[s]] = 0
            lab[user[s][0]] = L[s]
            method[s] = user[s][1]
    vox = float(np.prod(ct.GetSpacing()))
    structures = {}
    for s in STRUCTURES:
        n = int((lab == L[s]).sum())
        if n == 0:
            raise ImageError(f"segmentation: {s} came out empty (method: {method.get(s)})")
        structures[s] = {"label": L[s], "voxels": n, "volume_mm3": n * vox, "method": method[s]}
    labels = params.labels or DEFAULT_LABELS
    if labels != DEFAULT_LABELS:
        missing = [s for s in STRUCTURES if s not in labels]
        if missing:
            raise ImageError(f"segment.labels: no label value for {', '.join(missing)}")
        lut = np.zeros(256, np.uint8)
        for s in STRUCTURES:
            lut[L[s]] = labels[s]
            structures[s]["label"] = int(labels[s])
        lab = lut[lab]
    report.update({"structures": structures, "labels": {s: int(labels[s]) for s in STRUCTURES},
                   "grid": "ct", "voxel_volume_mm3": vox, "elapsed_s": time.perf_counter() - t0,
                   "params": params.model_dump()})
    return _like(lab, ct), report

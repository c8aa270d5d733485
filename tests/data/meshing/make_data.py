"""Build the compact meshing test data from the public data in ../shared/data (run once by the
developer; tests only read the files this writes).  See SOURCE.md.

    python tests/data/meshing/make_data.py /work/shared/data
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent


def _save(verts, faces, path):
    import trimesh
    m = trimesh.Trimesh(np.asarray(verts, float), np.asarray(faces, np.int64), process=True)
    parts = m.split(only_watertight=False)
    if len(parts) > 1:  # decimation debris: keep the pieces with >= 2 % of the faces
        m = trimesh.util.concatenate([p for p in parts if len(p.faces) >= 0.02 * len(m.faces)])
    trimesh.repair.fix_normals(m)
    if m.is_watertight and m.volume < 0:
        m.invert()
    path.parent.mkdir(parents=True, exist_ok=True)
    m.export(path, file_type="stl")  # binary STL
    print(path.name, len(m.faces), "faces, watertight", m.is_watertight)


def _decimate(v, f, n_faces):
    import fast_simplification
    if len(f) <= n_faces:
        return v, f
    return fast_simplification.simplify(v.astype(np.float32), f.astype(np.int32),
                                        1.0 - n_faces / len(f))


def label_surface(img, label, sigma_vox=0.8, n_faces=6000, crop=None):
    """Marching cubes of a smoothed binary mask of ``label``, in LPS physical mm."""
    import SimpleITK as sitk
    from scipy.ndimage import gaussian_filter
    from skimage.measure import marching_cubes
    arr = sitk.GetArrayFromImage(img)  # (k, j, i)
    mask = (arr == label).astype(np.float32)
    sp = np.array(img.GetSpacing())[::-1]
    sm = gaussian_filter(mask, sigma_vox * sp.min() / sp)
    sm = np.pad(sm, 1)
    v, f, _, _ = marching_cubes(sm, 0.5)
    v = v[:, ::-1] - 1.0  # (i, j, k) index
    D = np.array(img.GetDirection()).reshape(3, 3)
    phys = np.asarray(img.GetOrigin()) + (v * np.array(img.GetSpacing())) @ D.T
    f = f[:, ::-1]
    if crop is not None:
        lo, hi = crop
        keepv = np.all((phys > lo) & (phys < hi), axis=1)
        keepf = keepv[f].all(axis=1)
        used = np.unique(f[keepf]); inv = -np.ones(len(phys), int); inv[used] = np.arange(len(used))
        phys, f = phys[used], inv[f[keepf]]
    return _decimate(phys, f, n_faces)


def make_pymskt(shared: Path):
    import SimpleITK as sitk
    img = sitk.ReadImage(str(shared / "pymskt" / "SAG_3D_DESS_RIGHT_bones_cart_men_fib-label.nrrd"))
    out = HERE / "pymskt"
    soft = {"femoral_cartilage": (1, 9000), "medial_tibial_cartilage": (2, 4000),
            "lateral_tibial_cartilage": (3, 4000), "patellar_cartilage": (4, 4000),
            "lateral_meniscus": (9, 4000), "medial_meniscus": (10, 4000)}
    allv = []
    for name, (lab, nf) in soft.items():
        v, f = label_surface(img, lab, n_faces=nf)
        allv.append(v)
        _save(v, f, out / f"{name}.stl")
    lo = np.concatenate(allv).min(0) - 6.0; hi = np.concatenate(allv).max(0) + 6.0
    for name, lab in {"femur": 5, "tibia": 6, "patella": 7}.items():
        v, f = label_surface(img, lab, n_faces=8000, crop=(lo, hi))
        _save(v, f, out / f"{name}.stl")


def make_lenhart(shared: Path):
    import trimesh
    g = shared / "lenhart2015" / "Geometry"
    out = HERE / "lenhart2015"

    def load(name):
        m = trimesh.load(g / name); m.apply_scale(1000.0)
        return m
    tc = load("lenhart2015-R-tibia-cartilage.stl")
    for comp in tc.split(only_watertight=False):
        side = "lateral" if comp.vertices[:, 2].mean() > 0 else "medial"
        _save(comp.vertices, comp.faces, out / f"{side}_tibial_cartilage.stl")
    ts = load("lenhart2015-R-tibia-subchondral-bone.stl")
    _save(ts.vertices, ts.faces, out / "tibia.stl")  # subchondral bone sheet = tibial bone side
    for src, dst, nf in [("lenhart2015-R-patella-cartilage.stl", "patellar_cartilage.stl", None),
                         ("lenhart2015-R-femur-cartilage_EXTRACTED.stl", "femoral_cartilage.stl", 12000),
                         ("lenhart2015-R-femur-subchondral-bone.stl", "femur.stl", 8000),
                         ("lenhart2015-R-patella-bone.stl", "patella.stl", 5000),
                         ("smith2019-R-medial-meniscus.stl", "medial_meniscus.stl", None),
                         ("smith2019-R-lateral-meniscus.stl", "lateral_meniscus.stl", None)]:
        m = load(src)
        v, f = (m.vertices, m.faces) if nf is None else _decimate(m.vertices, m.faces, nf)
        _save(v, f, out / dst)


if __name__ == "__main__":
    shared = Path(sys.argv[1] if len(sys.argv) > 1 else "/work/shared/data")
    make_pymskt(shared)
    make_lenhart(shared)

"""Label map -> surface: analytic shapes on rotated, anisotropic grids, Taubin volume
preservation, surface distances, file I/O, the stage entry, and every structure of a real
knee label map."""
import json
import math
from pathlib import Path

import numpy as np
import pytest

from kneeprep.errors import MeshError
from kneeprep.geometry import surfaces as S
from kneeprep.geometry.params import SurfaceParams
from kneeprep.model.model import TriSurface

DATA = Path(__file__).parent / "data" / "surfaces"
KNEE = DATA / "SAG_3D_DESS_RIGHT_bones_cart_men_fib-label.nrrd"
KNEE_LABELS = {"femoral_cartilage": 1, "medial_tibial_cartilage": 2,
               "lateral_tibial_cartilage": 3, "patellar_cartilage": 4, "femur": 5, "tibia": 6,
               "patella": 7, "fibula": 8, "lateral_meniscus": 9, "medial_meniscus": 10}
SPACING = np.array([0.5, 0.6, 0.7])


def _direction(reflect: bool) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    d = Rotation.from_euler("xyz", [20, -35, 50], degrees=True).as_matrix()
    return d @ np.diag([1, 1, -1]) if reflect else d


def _label_image(inside, size=(48, 44, 40), reflect=False, value=1, extra=None,
                 centre_index=None):
    """Label image whose voxel centres p satisfy inside(p - centre); returns (img, centre)."""
    import SimpleITK as sitk

    D, origin = _direction(reflect), np.array([10.0, -20.0, 30.0])
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in size], indexing="ij"), -1).reshape(-1, 3)
    P = origin + (idx * SPACING) @ D.T
    ci = np.array(size) / 2 if centre_index is None else np.asarray(centre_index, float)
    centre = origin + (ci * SPACING) @ D.T
    lab = np.where(inside(P - centre), value, 0).astype(np.uint8)
    if extra is not None:
        lab = np.where(extra(P - centre), 2, lab).astype(np.uint8)
    img = sitk.GetImageFromArray(lab.reshape(size).transpose(2, 1, 0))
    img.SetSpacing(tuple(SPACING))
    img.SetOrigin(tuple(origin))
    img.SetDirection(tuple(D.ravel()))
    return img, centre


R = 8.0


def _sphere(p):
    return np.linalg.norm(p, axis=1) <= R


def _icosphere(r=10.0, sub=4, centre=(0, 0, 0)):
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=sub, radius=r)
    return TriSurface(np.asarray(m.vertices) + centre, np.asarray(m.faces, dtype=np.int64))


def test_index_to_physical_matches_simpleitk():
    img, _ = _label_image(_sphere, reflect=True)
    A, o = S._index_to_physical(img)
    rng = np.random.default_rng(0)
    for ci in rng.uniform(0, 40, (5, 3)):
        ref = img.TransformContinuousIndexToPhysicalPoint(tuple(float(c) for c in ci))
        np.testing.assert_allclose(o + A @ ci, ref, atol=1e-9)


@pytest.mark.parametrize("reflect", [False, True])
def test_sphere_on_rotated_grid(reflect):
    img, c = _label_image(_sphere, reflect=reflect)
    surf = S.label_to_surface(img, 1, SurfaceParams())
    v, f = surf.vertices, surf.faces
    assert S.is_watertight(f)
    area, vol = S.mesh_area(v, f), S.mesh_volume(v, f)
    assert vol > 0  # outward faces, also when the direction matrix reflects
    r = np.linalg.norm(v - c, axis=1)  # distance to the analytic surface is |r - R|
    assert np.abs(r - R).mean() < 0.07
    assert np.abs(r - R).max() < 0.25  # half the finest voxel spacing
    assert area == pytest.approx(4 * math.pi * R * R, rel=0.01)
    assert vol == pytest.approx(4 / 3 * math.pi * R ** 3, rel=0.005)
    # smoothing removed the staircase: the raw voxel boundary has far more area
    vb = S.voxel_boundary_surface(img, 1)
    vb_err = S.mesh_area(vb.vertices, vb.faces) / (4 * math.pi * R * R) - 1
    assert vb_err > 0.05 and abs(area / (4 * math.pi * R * R) - 1) < vb_err / 5
    # outward normals point away from the centre
    fc = v[f].mean(axis=1)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    assert np.all(np.einsum("ij,ij->i", fn, fc - c) > 0)


def test_sphere_cut_by_field_of_view():
    """A sphere whose centre lies 3 voxels inside the image's i = 0 face: the surface is closed
    by a flat cap on the image boundary (the voxel face plane i = -0.5)."""
    img, c = _label_image(_sphere, centre_index=(3, 22, 20))
    surf = S.label_to_surface(img, 1)
    v, f = surf.vertices, surf.faces
    assert S.is_watertight(f)
    d = 3.5 * SPACING[0]  # centre to the cutting plane
    t = R - d
    expect = 4 / 3 * math.pi * R ** 3 - math.pi * t * t * (3 * R - t) / 3
    assert S.mesh_volume(v, f) == pytest.approx(expect, rel=0.01)
    D = _direction(False)
    plane = (v - (c - d * D[:, 0])) @ D[:, 0]  # signed distance from the cutting plane
    # the cap stays on the plane; rim rounding and the volume-restoring normal offset move it
    # by a few hundredths of a mm (measured -0.049 mm)
    assert plane.min() > -0.1 and np.percentile(np.abs(plane), 1) < 0.01
    r = np.linalg.norm(v - c, axis=1)
    rim = plane > 1.0  # away from the cap rim, vertices lie on the sphere
    assert np.abs(r[rim] - R).mean() < 0.07


def test_area_volume_match_vtk():
    import pyvista as pv

    img, _ = _label_image(_sphere, reflect=True)
    surf = S.label_to_surface(img, 1)
    pd = pv.PolyData(surf.vertices, np.hstack([np.full((len(surf.faces), 1), 3), surf.faces]).ravel())
    assert S.mesh_area(surf.vertices, surf.faces) == pytest.approx(pd.area, rel=1e-10)
    assert S.mesh_volume(surf.vertices, surf.faces) == pytest.approx(pd.volume, rel=1e-8)


def test_box_on_rotated_grid():
    H = np.array([6.0, 4.0, 3.0])  # half sizes, box aligned with the physical axes
    img, c = _label_image(lambda p: np.all(np.abs(p) <= H, axis=1))
    surf = S.label_to_surface(img, 1)
    v, f = surf.vertices, surf.faces
    assert S.is_watertight(f)
    q = np.abs(v - c) - H
    sd = np.where(np.all(q < 0, axis=1), q.max(axis=1), np.linalg.norm(np.maximum(q, 0), axis=1))
    assert np.abs(sd).mean() < 0.1
    assert np.abs(sd).max() < 0.35  # half the coarsest voxel spacing
    assert S.mesh_volume(v, f) == pytest.approx(8 * H.prod(), rel=0.015)
    # edges and corners are rounded at the voxel scale: a little area is lost
    a = 8 * (H[0] * H[1] + H[0] * H[2] + H[1] * H[2])
    assert 0.9 * a < S.mesh_area(v, f) < 1.01 * a


def test_taubin_preserves_volume_and_smooths():
    rng = np.random.default_rng(1)
    s = _icosphere(10.0, 4)
    n = s.vertices / np.linalg.norm(s.vertices, axis=1, keepdims=True)
    noisy = s.vertices + n * rng.normal(0, 0.2, (len(n), 1))
    v0 = S.mesh_volume(s.vertices, s.faces)
    sm = S.taubin_smooth(noisy, s.faces, 20, 0.5, -0.53)
    assert abs(S.mesh_volume(sm, s.faces) / v0 - 1) < 0.01
    # radial noise std 0.20 -> 0.06 mm measured; require at least a factor 2
    assert np.linalg.norm(sm, axis=1).std() < 0.5 * np.linalg.norm(noisy, axis=1).std()
    lap = S.taubin_smooth(noisy, s.faces, 20, 0.5, -1e-9)  # plain Laplacian: shrinks
    assert S.mesh_volume(lap, s.faces) / v0 - 1 < -0.03


def test_surface_distance_concentric_spheres():
    a, b = _icosphere(10.0, 5), _icosphere(10.5, 5)
    d = S.surface_distance(a, b)
    # chord sag of the icosphere (edge ~0.3 mm) is < 0.01 mm
    for key in ("a_to_b", "b_to_a", "symmetric"):
        assert d[key]["mean"] == pytest.approx(0.5, abs=0.01)
        assert d[key]["p95"] == pytest.approx(0.5, abs=0.015)
        assert d[key]["max"] == pytest.approx(0.5, abs=0.015)
    same = S.surface_distance(a, a)
    assert same["symmetric"]["max"] < 1e-9
    shifted = S.surface_distance(a, _icosphere(10.0, 5, centre=(0.0, 0.0, 2.0)))
    assert shifted["symmetric"]["max"] == pytest.approx(2.0, abs=0.02)  # at the poles


def test_surface_report_sphere():
    img, _ = _label_image(_sphere)
    surf = S.label_to_surface(img, 1)
    rep = S.surface_report(surf, img, 1)
    json.dumps(rep, allow_nan=False)
    assert rep["watertight"] and rep["n_components"] == 1 and rep["euler_characteristic"] == 2
    assert rep["n_folded_edges"] == 0
    assert rep["n_faces"] == len(surf.faces)
    d = rep["distance_to_voxel_boundary"]["symmetric"]
    assert d["mean"] < 0.1 and d["p95"] < 0.25
    assert abs(rep["relative_volume_change"]) < 0.002
    assert rep["voxel_boundary"]["voxel_volume_mm3"] == pytest.approx(
        4 / 3 * math.pi * R ** 3, rel=0.01)
    tq = rep["triangle_quality"]
    assert tq["min_angle_deg"]["median"] > 35 and tq["fraction_min_angle_below_10deg"] < 0.05
    bare = S.surface_report(surf)
    assert "distance_to_voxel_boundary" not in bare and bare["area_mm2"] == rep["area_mm2"]


def _glue(points, faces):
    """Add a face that makes edge (f0[0], f0[1]) non-manifold (three faces)."""
    faces = np.asarray(faces)
    return np.asarray(points), np.vstack([faces, [[faces[0, 0], faces[0, 1], faces[5, 2]]]])


def test_decimation_falls_back_when_non_manifold(monkeypatch):
    import fast_simplification
    import pyvista as pv

    s = _icosphere(10.0, 5)  # mean edge ~0.3 mm
    monkeypatch.setattr(fast_simplification, "simplify",
                        lambda p, f, target_reduction: _glue(p, f))
    v, f = S._decimate(s.vertices, s.faces, 0.8)  # VTK quadric decimation takes over
    assert S.is_watertight(f) and len(f) < 0.3 * len(s.faces)
    orig = pv.PolyData.decimate
    monkeypatch.setattr(pv.PolyData, "decimate", lambda self, *a, **k: pv.PolyData(
        *_glue_pd(orig(self, *a, **k))))
    with pytest.warns(RuntimeWarning, match="full-resolution"):
        v, f = S._decimate(s.vertices, s.faces, 0.8)
    assert len(f) == len(s.faces)


def _glue_pd(pd):
    p, f = _glue(pd.points, np.asarray(pd.faces).reshape(-1, 4)[:, 1:])
    return p, np.hstack([np.full((len(f), 1), 3), f]).ravel()


def test_folded_edges():
    v = np.array([(0, 0, 0), (1, 0, 0), (0, 1, 0), (1, 1, 0)], float)
    f = np.array([[0, 1, 2], [2, 1, 3]])
    assert S.folded_edges(v, f) == 0  # flat pair
    v[3] = (0.2, 0.2, 0.0)  # second triangle folded back over the first
    assert S.folded_edges(v, f) == 1
    ball = _icosphere(5.0, 3)
    assert S.folded_edges(ball.vertices, ball.faces) == 0


def test_empty_label_raises():
    img, _ = _label_image(_sphere)
    with pytest.raises(MeshError, match="label 7"):
        S.label_to_surface(img, 7)


def test_one_voxel_wire():
    """Smoothing cannot keep a one-voxel wire: a clear error naming the structure; without
    smoothing it meshes."""
    import SimpleITK as sitk

    a = np.zeros((12, 12, 30), np.uint8)
    a[6, 6, 5:25] = 1
    img = sitk.GetImageFromArray(a)
    with pytest.raises(MeshError, match="'wire' \\(label 1\\).*volume"):
        S.label_to_surface(img, 1, SurfaceParams(), name="wire")
    surf = S.label_to_surface(img, 1, SurfaceParams(presmooth_sigma_vox=0.0, smoothing="none"))
    assert S.is_watertight(surf.faces)
    assert S.mesh_volume(surf.vertices, surf.faces) == pytest.approx(
        S.mesh_volume(*(lambda r: (r.vertices, r.faces))(S.voxel_boundary_surface(img, 1))))


def test_run_surfaces_missing_labels(tmp_path):
    from kneeprep.errors import KneeprepError

    with pytest.raises(KneeprepError, match="nope.nii.gz"):
        S.run_surfaces(tmp_path / "nope.nii.gz", {"femur": 5}, SurfaceParams(), tmp_path / "out")
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("suffix", S.SURFACE_SUFFIXES)
def test_surface_io_roundtrip(tmp_path, suffix):
    s = _icosphere(5.0, 3)
    path = S.write_surface(s, tmp_path / f"ball{suffix}")
    assert [p.name for p in tmp_path.iterdir()] == [f"ball{suffix}"]
    back = S.read_surface(path)
    assert back.faces.shape == s.faces.shape and back.vertices.shape == s.vertices.shape
    assert S.is_watertight(back.faces)
    assert S.mesh_volume(back.vertices, back.faces) == pytest.approx(
        S.mesh_volume(s.vertices, s.faces), rel=1e-6)
    if suffix == ".stl":  # binary STL: 80-byte header + count + 50 bytes per triangle
        assert path.stat().st_size == 84 + 50 * len(s.faces)


def test_read_surface_bad_files(tmp_path):
    good = S.write_surface(_icosphere(5.0, 2), tmp_path / "good.stl")
    bad = {"garbage.stl": b"not a mesh\x00\x01\x02", "header.ply": b"ply\nformat ascii 1.0\n",
           "empty.obj": b"", "random.vtp": bytes(range(256)), "junk.vtk": b"junk",
           "truncated.stl": good.read_bytes()[:3000]}
    for name, data in bad.items():
        (tmp_path / name).write_bytes(data)
        with pytest.raises(MeshError, match=name):
            S.read_surface(tmp_path / name)
    with pytest.raises(MeshError, match="missing.stl: file not found"):
        S.read_surface(tmp_path / "missing.stl")
    with pytest.raises(MeshError, match="unsupported"):
        S.read_surface(tmp_path / "a.xyz")


def test_run_surfaces_and_failure_keeps_old_results(tmp_path):
    import SimpleITK as sitk

    img2, _ = _label_image(lambda p: np.linalg.norm(p - [-5, 0, 0], axis=1) <= 4.0,
                           extra=lambda p: np.linalg.norm(p - [6, 0, 0], axis=1) <= 3.0)
    labels = tmp_path / "labels.nrrd"
    sitk.WriteImage(img2, str(labels))
    out = tmp_path / "surfaces"
    entry = S.run_surfaces(labels, {"ball_a": 1, "ball_b": 2}, SurfaceParams(), out)
    assert sorted(p.name for p in out.iterdir()) == ["ball_a.stl", "ball_b.stl",
                                                     "surface_report.json"]
    rep = json.loads((out / "surface_report.json").read_text())
    for name, r_expect in (("ball_a", 4.0), ("ball_b", 3.0)):
        r = rep["structures"][name]
        assert r["watertight"]
        assert r["volume_mm3"] == pytest.approx(4 / 3 * math.pi * r_expect ** 3, rel=0.03)
        assert entry["summary"][name]["distance_mean_mm"] < 0.1
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    with pytest.raises(MeshError, match="'ball_c'"):
        S.run_surfaces(labels, {"ball_a": 1, "ball_c": 3}, SurfaceParams(), out)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["labels.nrrd", "surfaces"]


@pytest.fixture(scope="module")
def knee_surfaces(tmp_path_factory):
    out = tmp_path_factory.mktemp("knee") / "surfaces"
    entry = S.run_surfaces(KNEE, KNEE_LABELS, SurfaceParams(), out)
    return out, entry


@pytest.mark.slow
def test_real_knee_every_structure(knee_surfaces):
    """Every structure of a real knee label map: watertight, one closed component, within the
    issue's targets (mean 0.25 mm, p95 1.0 mm) of its voxel boundary, volume kept."""
    out, entry = knee_surfaces
    rep = json.loads((out / "surface_report.json").read_text())["structures"]
    assert set(rep) == set(KNEE_LABELS)
    lines = []
    for name, r in rep.items():
        d = r["distance_to_voxel_boundary"]["symmetric"]
        lines.append(f"{name:26s} faces {r['n_faces']:6d} mean {d['mean']:.3f} p95 {d['p95']:.3f} "
                     f"max {d['max']:.3f} dV {100 * r['relative_volume_change']:+.2f} % "
                     f"folds {r['n_folded_edges']} chi {r['euler_characteristic']}")
        assert r["watertight"], name
        assert r["n_components"] == 1, name
        assert r["volume_mm3"] > 0, name
        assert d["mean"] <= 0.25 and d["p95"] <= 1.0, name
        assert abs(r["relative_volume_change"]) < 0.01, name
        assert abs(r["extraction"]["volume_change_before_restore"]) < 0.02, name
        back = S.read_surface(out / f"{name}.stl")
        assert len(back.faces) == r["n_faces"] and S.is_watertight(back.faces), name
    print("\n" + "\n".join(lines))


def _noisy_sheet(thickness=1.2, flip=0.15, seed=0, rc=15.0):
    """A curved plate (cylindrical shell segment, radius rc, ~2 voxels thick, 80 deg x 18 mm)
    on the rotated anisotropic grid, with a fraction ``flip`` of the voxels next to its faces
    (both sides) flipped at random: like a thin, noisy segmented cartilage."""
    import SimpleITK as sitk
    from scipy import ndimage

    def inside(p):
        r = np.hypot(p[:, 0], p[:, 2] + rc)
        ang = np.degrees(np.arctan2(p[:, 0], p[:, 2] + rc))
        return (np.abs(r - rc) <= thickness / 2) & (np.abs(ang) <= 40) & (np.abs(p[:, 1]) <= 9)

    img, _ = _label_image(inside, size=(56, 44, 40))
    a = sitk.GetArrayFromImage(img)
    m = a > 0
    layer = (m & ~ndimage.binary_erosion(m)) | (ndimage.binary_dilation(m) & ~m)
    a = np.where(layer & (np.random.default_rng(seed).random(a.shape) < flip), 1 - a, a)
    out = sitk.GetImageFromArray(a.astype(np.uint8))
    out.CopyInformation(img)
    return out


def test_thin_noisy_sheet_keeps_volume():
    """The Gaussian presmoothing takes volume from a thin noisy sheet (measured -4.9 % at the
    0.5 level, beyond the 2 % limit: the failure seen on segmented patellar cartilage); the
    volume-matched level restores it, and the surface stays within the issue's distance
    targets of the voxel boundary."""
    img = _noisy_sheet()
    with pytest.raises(MeshError, match="'sheet' \\(label 1\\).*volume"):
        S.label_to_surface(img, 1, SurfaceParams(volume_matched_level=False), name="sheet")
    surf, info = S._label_to_surface(img, 1, SurfaceParams(), "sheet")
    assert info["smoothed_volume_change_at_level_0.5"] < -0.03  # the blur's loss is real
    assert 0.3 <= info["presmooth_level"] < 0.49
    assert abs(info["volume_change_before_restore"]) < 0.01
    rep = S.surface_report(surf, img, 1)
    assert rep["watertight"] and rep["n_components"] == 1
    # the restored volume is the cleaned binary's; the report's reference also holds the
    # stray flipped voxels the largest-component step drops (measured 0.36 % of the volume)
    assert rep["volume_mm3"] == pytest.approx(info["reference_volume_mm3"], rel=1e-3)
    assert abs(rep["relative_volume_change"]) < 0.01
    assert rep["distance_mean_mm"] <= 0.25 and rep["distance_p95_mm"] <= 1.0


def test_volume_matched_level_leaves_thick_shapes_at_half():
    """A sphere loses almost no volume to the blur: the level stays at 0.5 and the surface is
    the one of the plain 0.5 level."""
    img, _ = _label_image(_sphere)
    _, info = S._label_to_surface(img, 1, SurfaceParams(), None)
    assert info["presmooth_level"] == 0.5
    assert abs(info["smoothed_volume_change_at_level_0.5"]) < 0.002


def test_subsampled_marching_cubes_on_fine_grid():
    """On a 0.15 mm grid (finer than max_grid_mm 0.4) marching cubes samples every 2nd voxel:
    about 4x fewer triangles before decimation, the same accuracy as the full grid."""
    import SimpleITK as sitk

    n, h, r = 120, 0.15, 7.0
    idx = (np.arange(n) - (n - 1) / 2) * h
    X, Y, Z = np.meshgrid(idx, idx, idx, indexing="ij")
    img = sitk.GetImageFromArray((X ** 2 + Y ** 2 + Z ** 2 <= r * r).astype(np.uint8))
    img.SetSpacing((h, h, h))
    img.SetOrigin((-(n - 1) / 2 * h,) * 3)
    out = {}
    for grid in (0.4, None):
        surf, info = S._label_to_surface(img, 1, SurfaceParams(max_grid_mm=grid), None)
        rr = np.linalg.norm(surf.vertices, axis=1)
        out[grid] = (info, np.abs(rr - r).mean(), np.abs(rr - r).max())
        assert S.is_watertight(surf.faces)
        assert S.mesh_volume(surf.vertices, surf.faces) == pytest.approx(4 / 3 * math.pi * r ** 3,
                                                                        rel=0.002)
    assert out[0.4][0]["marching_cubes_step"] == [2, 2, 2]
    assert out[None][0]["marching_cubes_step"] == [1, 1, 1]
    assert out[0.4][0]["marching_cubes_faces"] < 0.3 * out[None][0]["marching_cubes_faces"]
    assert out[0.4][1] < 0.03 and out[0.4][2] < 0.1  # h / 2 = 0.075 mm

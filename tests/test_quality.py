"""Mesh-quality metrics: closed-form answers and a cross-check against VTK's vtkMeshQuality."""
import json
import math

import numpy as np
import pytest

from kneeprep.errors import MeshError
from kneeprep.geometry.params import QualityThresholds
from kneeprep.geometry.quality import (HEX_EDGES, HEX_FACES, hex_quality, summarize,
                                       tri_quality, write_quality_vtu)

CUBE = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0],
                 [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]], dtype=float)
ONE = np.arange(8)[None]


def q1(nodes):
    return {k: float(v[0]) for k, v in hex_quality(nodes, ONE).items()}


def rotation(rng):
    a, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return a * np.sign(np.linalg.det(a))


def test_unit_cube():
    q = q1(CUBE)
    assert q["scaled_jacobian"] == pytest.approx(1.0, abs=1e-14)
    assert q["jacobian"] == pytest.approx(1.0, abs=1e-14)
    assert q["jacobian_ratio"] == pytest.approx(1.0, abs=1e-14)
    assert q["aspect_ratio"] == pytest.approx(1.0, abs=1e-14)
    assert q["skew"] == pytest.approx(0.0, abs=1e-14)
    assert q["taper"] == pytest.approx(0.0, abs=1e-14)
    assert q["warpage"] == pytest.approx(0.0, abs=1e-12)
    assert q["volume"] == pytest.approx(1.0, abs=1e-14)


def test_box_rotated_translated():
    rng = np.random.default_rng(3)
    R = rotation(rng)
    x = (CUBE * [2.0, 3.0, 5.0]) @ R.T + [10.0, -4.0, 7.0]
    q = q1(x)
    assert q["scaled_jacobian"] == pytest.approx(1.0, abs=1e-12)
    assert q["jacobian"] == pytest.approx(30.0, rel=1e-12)
    assert q["volume"] == pytest.approx(30.0, rel=1e-12)
    assert q["aspect_ratio"] == pytest.approx(2.5, rel=1e-12)
    assert q["skew"] == pytest.approx(0.0, abs=1e-12)
    assert q["taper"] == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("s", [0.2, 0.5, 1.0, 2.0])
def test_shear(s):
    x = CUBE.copy()
    x[4:, 0] += s  # x' = x + s z
    q = q1(x)
    assert q["scaled_jacobian"] == pytest.approx(1 / math.sqrt(1 + s * s), rel=1e-12)
    assert q["skew"] == pytest.approx(s / math.sqrt(1 + s * s), rel=1e-12)
    assert q["aspect_ratio"] == pytest.approx(math.sqrt(1 + s * s), rel=1e-12)
    assert q["jacobian"] == pytest.approx(1.0, rel=1e-12)
    assert q["jacobian_ratio"] == pytest.approx(1.0, rel=1e-12)
    assert q["volume"] == pytest.approx(1.0, rel=1e-12)
    assert q["taper"] == pytest.approx(0.0, abs=1e-12)
    assert q["warpage"] == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("t", [0.9, 0.5, 0.2])
def test_taper_frustum(t):
    """Top face shrunk by t about its centre: a square frustum."""
    x = CUBE.copy()
    x[4:, :2] = 0.5 + (x[4:, :2] - 0.5) * t
    a = (1 - t) / 2
    q = q1(x)
    assert q["taper"] == pytest.approx((1 - t) / (1 + t), rel=1e-12)
    assert q["scaled_jacobian"] == pytest.approx(1 / math.sqrt(1 + 2 * a * a), rel=1e-12)
    assert q["jacobian"] == pytest.approx(t * t, rel=1e-12)
    assert q["jacobian_ratio"] == pytest.approx(t * t, rel=1e-12)
    assert q["volume"] == pytest.approx((1 + t + t * t) / 3, rel=1e-12)  # frustum formula
    assert q["aspect_ratio"] == pytest.approx(math.sqrt(1 + 2 * a * a) / t, rel=1e-12)
    assert q["skew"] == pytest.approx(0.0, abs=1e-12)
    assert q["warpage"] == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("w", [0.1, 0.5, 1.0])
def test_warped_top_face(w):
    """Node 6 lifted by w: z = zeta (1 + w xi eta) on the unit cube."""
    x = CUBE.copy()
    x[6, 2] += w
    q = q1(x)
    assert q["warpage"] == pytest.approx(math.degrees(math.acos(1 / (1 + w * w))), rel=1e-9)
    assert q["volume"] == pytest.approx(1 + w / 4, rel=1e-12)  # int (1 + w xi eta)
    assert q["jacobian"] == pytest.approx(1.0, rel=1e-12)
    assert q["jacobian_ratio"] == pytest.approx(1 / (1 + w), rel=1e-12)


def test_flat_element_is_zero():
    x = CUBE.copy()
    x[4:] = x[:4] + [0.5, 0.0, 0.0]  # top face lies in the bottom plane
    q = q1(x)
    assert q["scaled_jacobian"] == 0.0
    assert q["jacobian"] == 0.0
    assert q["volume"] == pytest.approx(0.0, abs=1e-15)


def test_collapsed_face_is_zero():
    x = CUBE.copy()
    x[5], x[6] = x[1], x[2]  # face 1-2-6-5 collapsed onto edge 1-2: a wedge
    q = q1(x)
    assert q["scaled_jacobian"] == 0.0
    assert q["jacobian"] == 0.0
    assert q["volume"] == pytest.approx(0.5, rel=1e-12)
    assert q["aspect_ratio"] == np.inf


def test_inverted():
    q = q1(CUBE[[4, 5, 6, 7, 0, 1, 2, 3]])  # mirrored: every corner inverted
    assert q["scaled_jacobian"] == pytest.approx(-1.0, abs=1e-14)
    assert q["jacobian"] == pytest.approx(-1.0, abs=1e-14)
    assert q["volume"] == pytest.approx(-1.0, abs=1e-14)
    assert q["jacobian_ratio"] == -np.inf
    x = CUBE.copy()
    x[6] = [0.3, 0.3, 0.3]  # node 6 pushed through the element: corner 6 inverted
    q = q1(x)
    a, b, d = x[5] - x[6], x[7] - x[6], x[2] - x[6]
    det6 = float(np.dot(a, np.cross(b, d)))
    assert det6 < 0
    assert q["jacobian"] == pytest.approx(det6, rel=1e-12)
    assert q["scaled_jacobian"] == pytest.approx(
        det6 / (np.linalg.norm(a) * np.linalg.norm(b) * np.linalg.norm(d)), rel=1e-12)
    assert q["jacobian_ratio"] < 0


def test_invariance_under_similarity():
    rng = np.random.default_rng(7)
    x = CUBE + rng.normal(0, 0.12, (8, 3))
    R, s = rotation(rng), 3.7
    q0, q = q1(x), q1(s * x @ R.T + [1.0, 2.0, 3.0])
    for k in ("scaled_jacobian", "jacobian_ratio", "aspect_ratio", "skew", "taper", "warpage"):
        assert q[k] == pytest.approx(q0[k], rel=1e-9, abs=1e-9), k
    assert q["volume"] == pytest.approx(q0["volume"] * s ** 3, rel=1e-12)
    assert q["jacobian"] == pytest.approx(q0["jacobian"] * s ** 3, rel=1e-12)


def test_bad_input():
    with pytest.raises(MeshError, match="shape"):
        hex_quality(CUBE[:, :2], ONE)
    with pytest.raises(MeshError, match="shape"):
        hex_quality(CUBE, ONE[:, :6])
    with pytest.raises(MeshError, match="outside"):
        hex_quality(CUBE, ONE + 1)
    with pytest.raises(MeshError, match="integers"):
        hex_quality(CUBE, ONE.astype(float))
    with pytest.raises(MeshError, match="non-finite"):
        hex_quality(np.where(CUBE == 1, np.nan, CUBE), ONE)


# ----------------------------------------------------------------- triangles

def test_triangle_equilateral_and_right():
    v = np.array([[0, 0, 0], [1, 0, 0], [0.5, math.sqrt(3) / 2, 0],
                  [0, 0, 1], [2, 0, 1], [0, 2, 1]], dtype=float)
    q = tri_quality(v, [[0, 1, 2], [3, 4, 5]])
    for k in ("aspect_ratio", "radius_ratio", "scaled_jacobian"):
        assert q[k][0] == pytest.approx(1.0, rel=1e-12)
    assert q["min_angle_deg"][0] == pytest.approx(60.0, rel=1e-12)
    assert q["max_angle_deg"][0] == pytest.approx(60.0, rel=1e-12)
    assert q["area"][0] == pytest.approx(math.sqrt(3) / 4, rel=1e-12)
    # right isosceles, legs 2: hypotenuse 2 sqrt2, area 2, R = sqrt2, r = 2 - sqrt2
    r2 = math.sqrt(2)
    assert q["area"][1] == pytest.approx(2.0, rel=1e-12)
    assert q["min_angle_deg"][1] == pytest.approx(45.0, rel=1e-12)
    assert q["max_angle_deg"][1] == pytest.approx(90.0, rel=1e-12)
    assert q["radius_ratio"][1] == pytest.approx(r2 / (2 * (2 - r2)), rel=1e-12)
    assert q["aspect_ratio"][1] == pytest.approx(2 * r2 * (4 + 2 * r2) / (4 * math.sqrt(3) * 2),
                                                 rel=1e-12)
    assert q["scaled_jacobian"][1] == pytest.approx(math.sin(math.pi / 4) * 2 / math.sqrt(3),
                                                    rel=1e-12)


def test_triangle_degenerate():
    v = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0]], dtype=float)
    q = tri_quality(v, [[0, 1, 2]])
    assert q["area"][0] == 0.0
    assert q["scaled_jacobian"][0] == 0.0
    assert q["aspect_ratio"][0] == np.inf
    assert q["max_angle_deg"][0] == pytest.approx(180.0)


# ------------------------------------------------------------- VTK cross-check

def _random_hexes(m, seed, noise):
    rng = np.random.default_rng(seed)
    x = CUBE[None] * rng.uniform(0.5, 2.0, (m, 1, 3)) + rng.normal(0, noise, (m, 8, 3))
    return x.reshape(-1, 3), np.arange(8 * m).reshape(m, 8), x


def _vtk_hex(nodes, elements, measure):
    import pyvista as pv
    import vtk
    from vtk.util.numpy_support import vtk_to_numpy

    m = len(elements)
    grid = pv.UnstructuredGrid(np.hstack([np.full((m, 1), 8), elements]).ravel(),
                               np.full(m, pv.CellType.HEXAHEDRON), nodes)
    f = vtk.vtkMeshQuality()
    f.SetInputData(grid)
    getattr(f, "SetHexQualityMeasureTo" + measure)()
    f.Update()
    return vtk_to_numpy(f.GetOutput().GetCellData().GetArray("Quality"))


def test_hex_against_vtk():
    nodes, el, x = _random_hexes(1500, 11, 0.15)  # includes some inverted elements
    q = hex_quality(nodes, el)
    assert (q["scaled_jacobian"] < 0).sum() > 5
    for ours, theirs in (("skew", "Skew"), ("taper", "Taper"), ("volume", "Volume"),
                         ("jacobian_ratio", "NodalJacobianRatio")):
        np.testing.assert_allclose(q[ours], _vtk_hex(nodes, el, theirs), rtol=1e-12, atol=1e-12,
                                   err_msg=ours)
    # VTK's Jacobian and scaled Jacobian also sample the element centre (principal axes);
    # kneeprep uses the corners only, so VTK = min(kneeprep, centre value).
    e1 = (x[:, 1] + x[:, 2] + x[:, 5] + x[:, 6]) - (x[:, 0] + x[:, 3] + x[:, 4] + x[:, 7])
    e2 = (x[:, 2] + x[:, 3] + x[:, 6] + x[:, 7]) - (x[:, 0] + x[:, 1] + x[:, 4] + x[:, 5])
    e3 = x[:, 4:].sum(axis=1) - x[:, :4].sum(axis=1)
    dc = np.einsum("mi,mi->m", e1, np.cross(e2, e3))
    sjc = dc / (np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1) * np.linalg.norm(e3, axis=1))
    np.testing.assert_allclose(np.minimum(q["scaled_jacobian"], sjc),
                               _vtk_hex(nodes, el, "ScaledJacobian"), atol=1e-12)
    np.testing.assert_allclose(np.minimum(q["jacobian"], dc / 64),
                               _vtk_hex(nodes, el, "Jacobian"), rtol=1e-12, atol=1e-12)
    # VTK's hex edge ratio takes the longest of edges 0-5 only (Verdict quirk); kneeprep's
    # aspect ratio uses all 12 edges. They agree wherever the longest edge is among 0-5.
    L = np.linalg.norm(x[:, HEX_EDGES[:, 1]] - x[:, HEX_EDGES[:, 0]], axis=2)
    vtk_er = _vtk_hex(nodes, el, "EdgeRatio")
    same = L[:, :6].max(axis=1) >= L[:, 6:].max(axis=1)
    assert 100 < same.sum() < len(el)
    np.testing.assert_allclose(q["aspect_ratio"][same], vtk_er[same], rtol=1e-12)
    np.testing.assert_allclose(L[:, :6].max(axis=1) / L.min(axis=1), vtk_er, rtol=1e-12)
    np.testing.assert_allclose(q["aspect_ratio"], L.max(axis=1) / L.min(axis=1), rtol=1e-12)


def test_warpage_against_vtk_quad():
    import pyvista as pv

    _, _, x = _random_hexes(300, 5, 0.1)
    faces = x[:, HEX_FACES]  # (m, 6, 4, 3)
    n = 6 * len(x)
    quads = pv.UnstructuredGrid(np.hstack([np.full((n, 1), 4), np.arange(4 * n).reshape(n, 4)]).ravel(),
                                np.full(n, pv.CellType.QUAD), faces.reshape(-1, 3))
    w = quads.cell_quality("warpage").cell_data["warpage"]  # Verdict: cos(warp angle)^3
    angle = np.degrees(np.arccos(np.clip(np.cbrt(w), -1, 1))).reshape(-1, 6).max(axis=1)
    q = hex_quality(x.reshape(-1, 3), np.arange(8 * len(x)).reshape(-1, 8))
    np.testing.assert_allclose(q["warpage"], angle, atol=1e-6)
    assert q["warpage"].max() > 10.0


def test_collapsed_edge_vtk_difference():
    """Documented difference: VTK returns VERDICT_DBL_MAX (1e30) for a zero-length corner
    edge, kneeprep 0 (a collapsed corner has no volume)."""
    x = CUBE.copy()
    x[5], x[6] = x[1], x[2]
    assert _vtk_hex(x, ONE, "ScaledJacobian")[0] >= 1e30
    assert q1(x)["scaled_jacobian"] == 0.0


def test_tri_against_vtk():
    import pyvista as pv

    rng = np.random.default_rng(2)
    m = 1000
    v = rng.normal(0, 1, (3 * m, 3))
    f = np.arange(3 * m).reshape(m, 3)
    q = tri_quality(v, f)
    names = {"aspect_ratio": "aspect_ratio", "radius_ratio": "radius_ratio",
             "min_angle_deg": "min_angle", "max_angle_deg": "max_angle",
             "scaled_jacobian": "scaled_jacobian", "area": "area"}
    vq = pv.PolyData(v, np.hstack([np.full((m, 1), 3), f]).ravel()).cell_quality(list(names.values()))
    for ours, theirs in names.items():
        np.testing.assert_allclose(q[ours], vq.cell_data[theirs], rtol=1e-11, err_msg=ours)


# ------------------------------------------------------------ summary and VTU

def test_summarize_thresholds():
    m = 1000
    sj = np.linspace(0.2, 1.0, m)  # 12.5 % below 0.3, 37.5 % below 0.5
    metrics = {"scaled_jacobian": sj, "jacobian": np.ones(m), "aspect_ratio": np.full(m, 2.0)}
    metrics["aspect_ratio"][:3] = 12.0
    s = summarize(metrics, QualityThresholds())
    json.dumps(s, allow_nan=False)
    checks = {c["name"]: c for c in s["checks"]}
    assert checks["min_scaled_jacobian"]["n_failing"] == int(np.sum(sj < 0.3))
    assert checks["scaled_jacobian_bulk"]["n_failing"] == int(np.sum(sj < 0.5))
    assert checks["scaled_jacobian_bulk"]["allowed_fraction"] == pytest.approx(0.01)
    assert checks["max_aspect_ratio"]["n_failing"] == 3
    assert checks["min_jacobian"]["passed"]
    assert not s["passed"]
    st = s["metrics"]["scaled_jacobian"]
    assert st["min"] == pytest.approx(0.2) and st["max"] == pytest.approx(1.0)
    assert st["median"] == pytest.approx(0.6)
    assert st["p1"] == pytest.approx(np.percentile(sj, 1))
    assert s["worst_elements"]["index"][0] == 0

    good = {"scaled_jacobian": np.r_[np.full(995, 0.9), np.full(5, 0.4)],
            "jacobian": np.ones(1000), "aspect_ratio": np.full(1000, 3.0)}
    s = summarize(good)
    assert s["passed"]  # 0.5 % below 0.5 is within the 1 % allowance


def test_summarize_nonfinite_json_safe():
    s = summarize({"aspect_ratio": np.array([1.0, np.inf, 2.0]),
                   "jacobian_ratio": np.array([-np.inf, 0.5, 1.0])})
    text = json.dumps(s, allow_nan=False)
    assert s["metrics"]["aspect_ratio"]["max"] is None
    assert s["metrics"]["aspect_ratio"]["n_nonfinite"] == 1
    assert s["metrics"]["jacobian_ratio"]["min"] is None
    assert {c["name"] for c in s["checks"]} == {"max_aspect_ratio"}
    assert "Infinity" not in text


def test_write_quality_vtu_roundtrip(tmp_path):
    import meshio
    import pyvista as pv

    nodes, el, _ = _random_hexes(50, 4, 0.05)
    q = hex_quality(nodes, el)
    axes = np.tile(np.eye(3), (len(el), 1, 1))
    path = tmp_path / "m.vtu"
    write_quality_vtu(nodes, el, q, path, extra_cell_data={"axes": axes},
                      point_data={"boundary": np.arange(len(nodes)) % 2})
    back = meshio.read(path)
    np.testing.assert_array_equal(back.cells_dict["hexahedron"], el)
    np.testing.assert_allclose(back.cell_data["scaled_jacobian"][0], q["scaled_jacobian"])
    assert back.cell_data["axes"][0].shape == (len(el), 9)
    assert list(tmp_path.iterdir()) == [path]
    # VTK reading the same file sees the same element geometry
    vt = pv.read(path).cell_quality("volume")
    np.testing.assert_allclose(vt.cell_data["volume"], q["volume"], rtol=1e-12)


def test_write_quality_vtu_bad_leaves_nothing(tmp_path):
    nodes, el, _ = _random_hexes(5, 4, 0.05)
    with pytest.raises(MeshError, match="bad"):
        write_quality_vtu(nodes, el, {"bad": np.zeros(3)}, tmp_path / "m.vtu")
    assert list(tmp_path.iterdir()) == []

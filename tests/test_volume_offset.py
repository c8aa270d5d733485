"""The boundary offset to the target's volume (kneeprep.geometry.volume_offset, S12-V)."""
import numpy as np
import pytest

from kneeprep.geometry.mesh_params import MeshParams
from kneeprep.geometry.quality import hex_volumes
from kneeprep.geometry.volume_offset import node_normals, offset_to_volume

#: C3D8 faces, outward for a right-handed element (S1..S6)
_FACES = np.array([[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6],
                   [3, 0, 4, 7]])


def _cube_mesh(n=3):
    """n^3 unit hexes filling [0, n]^3; (nodes, elements, outward boundary quads)."""
    g = np.stack(np.meshgrid(*[np.arange(n + 1.0)] * 3, indexing="ij"), -1)
    idx = np.arange(g[..., 0].size).reshape(g.shape[:3])
    el = []
    for i in range(n):
        for j in range(n):
            for k in range(n):
                el.append([idx[i, j, k], idx[i + 1, j, k], idx[i + 1, j + 1, k], idx[i, j + 1, k],
                           idx[i, j, k + 1], idx[i + 1, j, k + 1], idx[i + 1, j + 1, k + 1],
                           idx[i, j + 1, k + 1]])
    el = np.array(el)
    q = el[:, _FACES].reshape(-1, 4)
    key = np.sort(q, axis=1)
    _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    return g.reshape(-1, 3), el, q[cnt[inv.ravel()] == 1]


def _box_surface(lo, hi):
    """The box [lo, hi]^3 as a finely triangulated morph.Surface (outward)."""
    import trimesh
    from kneeprep.geometry.morph import Surface
    b = trimesh.creation.box(extents=[hi - lo] * 3)
    b.apply_translation([0.5 * (lo + hi)] * 3)
    b = b.subdivide().subdivide().subdivide()
    return Surface(np.asarray(b.vertices), np.asarray(b.faces))


def test_node_normals_of_a_cube_point_outward():
    X, el, bq = _cube_mesh(2)
    N = node_normals(X, bq)
    c = np.full(3, 1.0)
    on = np.unique(bq)
    assert np.allclose(np.linalg.norm(N[on], axis=1), 1.0)
    assert ((N[on] * (X[on] - c)).sum(1) > 0).all()  # outward
    # a face-centre node: the face normal; a corner: the body diagonal
    i_face = np.flatnonzero((X == [1, 1, 2]).all(1))[0]
    i_corner = np.flatnonzero((X == [2, 2, 2]).all(1))[0]
    np.testing.assert_allclose(N[i_face], [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(N[i_corner], np.full(3, 1 / np.sqrt(3)), atol=1e-12)
    assert not N[np.setdiff1d(np.arange(len(X)), on)].any()  # the interior node stays 0


#: d(volume)/d(offset) of the 3 mm cube of unit hexes [mm^2]: per face, the bilinear quads give
#: its 4 inner nodes weight 1 (their normal along the face's axis), its 8 edge nodes 1/2 (normal
#: at 45 deg: 1/sqrt 2 of the offset along the axis) and its 4 corners 1/4 (1/sqrt 3)
_SLOPE = 6 * (4 + 8 * 0.5 / np.sqrt(2) + 4 * 0.25 / np.sqrt(3))


def test_offset_brings_the_volume_of_a_cube_to_its_larger_target():
    """A 3 mm cube inside the box [-0.02, 3.02]^3: the offset is the volume deficit over the
    slope (_SLOPE, 44.4 mm^2) and the volume ends within the second-order error of the target's;
    the volume target (-3.9 % before) is met, the others stay met."""
    X, el, bq = _cube_mesh(3)
    e = 0.02
    box = _box_surface(-e, 3 + e)
    vt = (3 + 2 * e) ** 3
    Y, info = offset_to_volume(X, el, [(bq, box)], vt, MeshParams(), cap=0.05)
    assert info["delta_mm"] == pytest.approx((vt - 27.0) / _SLOPE, rel=1e-3)
    assert info["volume_error_before"] == pytest.approx(27.0 / vt - 1)
    # what is left is second order in the offset: below delta^2 x the cube's 12 edges x 3 mm
    d = info["delta_mm"]
    assert 0 < abs(float(hex_volumes(Y, el).sum()) - vt) < d * d * 36.0
    assert abs(float(hex_volumes(Y, el).sum()) / vt - 1) < 0.05 * abs(27.0 / vt - 1)
    assert info["volume_error_after"] == pytest.approx(float(hex_volumes(Y, el).sum()) / vt - 1)
    assert info["unmet_before"] == ["volume"] and info["unmet_after"] == []  # -3.9 % -> ~0
    inner = np.setdiff1d(np.arange(len(X)), np.unique(bq))
    np.testing.assert_array_equal(Y[inner], X[inner])  # interior nodes do not move


def test_offset_is_capped_halved_and_refused_by_the_targets():
    """The cube's own surface as the target but a volume 10 % larger: the wanted offset (2.7 /
    44.4 = 0.061 mm) is capped at 0.05 mm; with max_max_distance 0.03 mm the whole offset (0.05 mm off) would lose the
    distance target, so half of it is taken; with 0.001 mm every try loses it: refused."""
    X, el, bq = _cube_mesh(3)
    box = _box_surface(0.0, 3.0)
    vt = 1.1 * 27.0
    Y, info = offset_to_volume(X, el, [(bq, box)], vt, MeshParams(), cap=0.05)
    assert info["delta_wanted_mm"] == pytest.approx(2.7 / _SLOPE, rel=1e-3)
    assert info["delta_mm"] == 0.05 and info["tries"] == 1
    p = MeshParams(max_max_distance=0.03)
    Y, info = offset_to_volume(X, el, [(bq, box)], vt, p, cap=0.05)
    assert info["delta_mm"] == 0.025 and info["tries"] == 2
    assert "max_distance" not in info["unmet_after"] and "volume" in info["unmet_after"]
    Y, info = offset_to_volume(X, el, [(bq, box)], vt, MeshParams(max_max_distance=0.001),
                               cap=0.05)
    assert info["delta_mm"] == 0.0 and info["tries"] == 4 and "refused" in info
    np.testing.assert_array_equal(Y, X)

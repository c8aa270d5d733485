"""Tests of kneeprep.geometry.closed_femoral: the face of a template laid out on a closed
target's part by the disk map instead of closest-point sliding."""
import numpy as np
import pytest

from kneeprep.geometry.closed_femoral import articular_sheet, place_face_on_part
from kneeprep.geometry.morph import Polyline, Surface


def _grid_tris(nu, nv):
    """Triangles of a (nu + 1) x (nv + 1) vertex grid (row-major, index i * (nv + 1) + j)."""
    f = []
    for i in range(nu):
        for j in range(nv):
            a = i * (nv + 1) + j; b = a + 1; c = a + nv + 1; d = c + 1
            f += [[a, c, d], [a, d, b]]
    return np.array(f, np.int64)


def _cylinder_patch(r=20.0, span_deg=60.0, height=30.0, n=60):
    """A patch of the cylinder x^2 + y^2 = r^2 (mm): angle 0..span, z 0..height."""
    th = np.radians(np.linspace(0, span_deg, n + 1))
    z = np.linspace(0, height, n + 1)
    T, Z = np.meshgrid(th, z, indexing="ij")
    v = np.column_stack([r * np.cos(T).ravel(), r * np.sin(T).ravel(), Z.ravel()])
    return Surface(v, _grid_tris(n, n))


def _template_face(r=20.5, span_deg=60.0, height=30.0, nu=12, nv=10, overhang=0.12):
    """A quad grid (nu x nv cells) on the cylinder of radius r reaching ``overhang`` x the
    patch's size past each of its edges (a registered template face larger than the part).
    Returns (nodes (n, 3), quads (q, 4), flat reference positions (n, 3))."""
    s = np.linspace(-overhang, 1 + overhang, nu + 1)
    t = np.linspace(-overhang, 1 + overhang, nv + 1)
    S, Tt = np.meshgrid(s, t, indexing="ij")
    th = np.radians(span_deg) * S.ravel()
    X = np.column_stack([r * np.cos(th), r * np.sin(th), height * Tt.ravel()])
    X0 = np.column_stack([S.ravel() * 20.0, Tt.ravel() * 30.0, np.zeros(S.size)])
    q = []
    for i in range(nu):
        for j in range(nv):
            a = i * (nv + 1) + j
            q.append([a, a + nv + 1, a + nv + 2, a + 1])
    return X, np.array(q, np.int64), X0


def _edges(q):
    e = np.concatenate([q[:, [k, (k + 1) % 4]] for k in range(4)])
    return np.unique(np.sort(e, axis=1), axis=0)


def test_closest_point_collapses_but_disk_map_does_not():
    part = _cylinder_patch()
    X, quads, X0 = _template_face()
    e = _edges(quads)
    # closest-point projection (the sliding fit's start): the overhanging rows land on the
    # part's boundary together, so edges across them have zero length
    Pc = part.closest(X)[0]
    Lc = np.linalg.norm(Pc[e[:, 0]] - Pc[e[:, 1]], axis=1)
    assert Lc.min() < 1e-6
    # the settings of the femoral sheet (morph.SHEET_RIM_DENSITY_SIGMA 4, 3 metric re-solves);
    # without the density smoothing the square corners take 0.46 mm edges (rounded outlines
    # of cartilage parts do not have such corners)
    Y, info = place_face_on_part(X, quads, part, X0, density_sigma=4.0, metric_iterations=3)
    assert Y is not None
    L = np.linalg.norm(Y[e[:, 0]] - Y[e[:, 1]], axis=1)
    # even layout of a 12 x 10 grid over a 20.9 x 30 mm patch: cells ~1.75 x 3 mm
    assert L.min() > 0.5 * 20.94 / 12
    # every node on the cylinder (radius 20), inside the patch
    rad = np.hypot(Y[:, 0], Y[:, 1])
    assert np.abs(rad - 20.0).max() < 0.02  # chord sag of the 1 deg triangles: r (1 - cos 0.5 deg)
    assert Y[:, 2].min() > -1e-9 and Y[:, 2].max() < 30.0 + 1e-9
    # rim nodes on the patch's boundary, up to the disk map's location error: a rim node's
    # disk position is on the unit circle, the sheet's boundary triangles end at the chords
    # between its loop vertices (0.35-0.5 mm apart here), so the clamped location can land
    # within about one loop edge of the boundary (docs/meshing.md, S5-H4: <= 0.18 mm)
    cnt = np.bincount(quads.ravel(), minlength=len(X))
    be = part.boundary_edges()
    rim_line = Polyline(part.v[be[:, 0]], part.v[be[:, 1]])
    rim_nodes = np.flatnonzero(cnt < 4)
    assert rim_line.closest(Y[rim_nodes])[1].max() < 0.25
    assert np.median(rim_line.closest(Y[rim_nodes])[1]) < 1e-6
    # no fold: every quad keeps the orientation of the template's (outward normal, +radial)
    a, b, c, d = (Y[quads[:, k]] for k in range(4))
    n = np.cross(c - a, d - b)
    cen = (a + b + c + d) / 4
    radial = cen * np.array([1.0, 1.0, 0.0])
    assert ((n * radial).sum(1) > 0).all()
    assert info["n_rim"] == len(rim_nodes)


def test_articular_sheet_drops_bow_tie_and_small_pieces():
    # a 4 x 4 cell square of the plane without the cells (1, 1) and (2, 2): its boundary runs
    # twice through the vertex (2, 2) (a bow tie, as where two parts of a label map's face
    # touch at a point), yet it is one edge-connected piece
    g = np.array([[i, j, 0.0] for i in range(5) for j in range(5)], float)
    f = _grid_tris(4, 4).reshape(4, 4, 2, 3)
    keep = np.ones((4, 4), bool); keep[1, 1] = keep[2, 2] = False
    f = f[keep].reshape(-1, 3)
    s0 = Surface(g, f)
    deg0 = np.bincount(s0.boundary_edges().ravel(), minlength=len(g))
    assert deg0[2 * 5 + 2] == 4
    s = articular_sheet(s0)
    assert s is not None
    deg = np.bincount(s.boundary_edges().ravel(), minlength=len(s.v))
    assert deg.max() <= 2  # no bow-tie vertex left
    # the two triangles at the bow-tie vertex go (cells (1, 2) and (2, 1) keep one each)
    assert len(s.f) == len(f) - 2
    assert np.allclose(s.v[np.unique(s.f)][:, 2], 0.0)
    # a part whose largest clean piece is under half of it (three equal squares) gives no sheet
    sq = _grid_tris(4, 4)
    v3 = np.concatenate([g, g + [10.0, 0.0, 0.0], g + [20.0, 0.0, 0.0]])
    f3 = np.concatenate([sq, sq + 25, sq + 50])
    assert articular_sheet(Surface(v3, f3)) is None


def test_place_face_on_part_refuses_part_without_sheet():
    # a closed tetrahedron-like surface has no boundary: no sheet, the caller keeps sliding
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
    f = np.array([[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]], np.int64)
    X, quads, X0 = _template_face(nu=2, nv=2)
    Y, info = place_face_on_part(X, quads, Surface(v, f), X0, 0.0, 0)
    assert Y is None and "skipped" in info


if __name__ == "__main__":
    pytest.main([__file__, "-q"])

"""Tests of kneeprep.geometry.closed_femoral: the face of a template laid out on a closed
target's part by the disk map instead of closest-point sliding."""
import numpy as np
import pytest

from kneeprep.geometry.closed_femoral import (_tri_jacobians, articular_sheet, cut_peninsulas,
                                              deep_in_top_disk, deep_pull_weights, map_face_uv,
                                              place_face_on_part, quad_corner_sj,
                                              relax_face_in_disk)
from kneeprep.geometry.param2d import map_face_onto_sheet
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


def _plane_grid(x0, x1, y0, y1, h, z=0.0):
    """A triangulated rectangle [x0, x1] x [y0, y1] at height z, cells h mm."""
    nx = int(round((x1 - x0) / h)); ny = int(round((y1 - y0) / h))
    xs = np.linspace(x0, x1, nx + 1); ys = np.linspace(y0, y1, ny + 1)
    v = np.array([[x, y, z] for x in xs for y in ys], float)
    return v, _grid_tris(nx, ny)


def _square_with_peninsula(width, length=10.0, h=0.25):
    """A 20 x 20 mm square sheet (z = 0) with a strip ``width`` x ``length`` mm attached to the
    middle of its right edge (vertices shared along the edge)."""
    v1, f1 = _plane_grid(0.0, 20.0, 0.0, 20.0, h)
    y0 = 10.0 - width / 2
    v2, f2 = _plane_grid(20.0, 20.0 + length, y0, y0 + width, h)
    v = np.concatenate([v1, v2]); f = np.concatenate([f1, f2 + len(v1)])
    # merge the strip's first column with the square's right edge
    key = np.round(v / 1e-6).astype(np.int64)
    _, first, inv = np.unique(key, axis=0, return_index=True, return_inverse=True)
    return Surface(v[first], inv.ravel()[f])


def test_cut_peninsulas_cuts_a_narrow_strip_at_its_neck_only():
    s = _square_with_peninsula(width=4.0)
    assert abs(s.area - 440.0) < 1e-6
    assert len(s.boundary_edges()) > 0
    # radius 2.5: the 4 mm strip has no face 2.5 mm inside it, so the opening removes it; the
    # square's four corners lose R^2 (1 - pi / 4) = 1.34 mm^2 each, under the 8 mm^2 minimum,
    # so they stay
    out, info = cut_peninsulas(s, 2.5, 8.0)
    assert info["pieces_cut"] == 1
    # the opening keeps what lies within R of the core (faces >= R from the rim): the core
    # reaches x = 20 - 1.5 at the neck (distance sqrt(1.5^2 + 2^2) = R to the neck corners),
    # so the strip is cut at x = 21 (one 0.25 mm cell of rounding): 36 mm^2 of its 40 go
    assert 36.0 - 0.5 <= info["area_cut_mm2"] <= 40.0
    assert out.centroid[:, 0].max() < 21.0 + 0.25
    assert abs(out.area - (440.0 - info["area_cut_mm2"])) < 1e-6
    # radius 1.5 (3 mm): the strip's middle is 2 mm from its edges, it is kept (corners too)
    out2, info2 = cut_peninsulas(s, 1.5, 8.0)
    assert info2["pieces_cut"] == 0 and len(out2.f) == len(s.f)
    # a large minimum area keeps the strip; radius 0 is off
    assert cut_peninsulas(s, 2.5, 50.0)[1]["pieces_cut"] == 0
    assert cut_peninsulas(s, 0.0, 8.0)[0] is s


def test_map_face_uv_is_map_face_onto_sheet_and_deep_shares_its_layout():
    # top sheet: the plane z = 2 over [0, 20] x [0, 30]; deep part: z = 0 over the same
    # rectangle; a 10 x 12 quad face registered a little off the top sheet
    vt, ft = _plane_grid(0.0, 20.0, 0.0, 30.0, 0.5, z=2.0)
    vd, fd = _plane_grid(0.0, 20.0, 0.0, 30.0, 0.5, z=0.0)
    vd2, fd2 = _plane_grid(0.0, 20.0, 0.0, 30.0, 0.7, z=0.0)
    nu, nv = 10, 12
    S, T = np.meshgrid(np.linspace(-1.0, 21.0, nu + 1), np.linspace(-1.0, 31.0, nv + 1),
                       indexing="ij")
    X = np.column_stack([S.ravel(), T.ravel(), np.full(S.size, 2.3)])
    q = np.array([[i * (nv + 1) + j, (i + 1) * (nv + 1) + j, (i + 1) * (nv + 1) + j + 1,
                   i * (nv + 1) + j + 1] for i in range(nu) for j in range(nv)], np.int64)
    Y, info, lay = map_face_uv(vt, ft, X, q, 4.0, 3, X_ref=X)
    Y2, info2 = map_face_onto_sheet(vt, ft, X, q, density_sigma=4.0, metric_iterations=3,
                                    X_ref=X)
    assert np.allclose(Y, Y2) and info == info2
    D, dinf = deep_in_top_disk(lay, Surface(vd, fd), lay["uv_q"])
    # the deep point of every node lies straight under it (the planes are parallel and the
    # deep part's vertices take the disk positions of their feet on the top sheet)
    assert np.allclose(D[:, 2], 0.0)
    assert np.abs(D[:, :2] - Y[:, :2]).max() < 1e-6
    # a deep part triangulated differently: the deep vertices' disk positions are exact, the
    # deep triangles are linear in the disk between them, so a node lands off its foot by the
    # map's non-linearity over one 0.7 mm cell only (measured 0.013 mm)
    D2, _ = deep_in_top_disk(lay, Surface(vd2, fd2), lay["uv_q"])
    assert np.allclose(D2[:, 2], 0.0)
    assert np.abs(D2[:, :2] - Y[:, :2]).max() < 0.05


def _quad_grid(n, h, z=0.0):
    """An n x n cell quad grid of spacing h mm at height z: (nodes (k, 3), quads (n^2, 4))."""
    S, T = np.meshgrid(np.arange(n + 1) * h, np.arange(n + 1) * h, indexing="ij")
    X = np.column_stack([S.ravel(), T.ravel(), np.full(S.size, z)])
    q = np.array([[i * (n + 1) + j, (i + 1) * (n + 1) + j, (i + 1) * (n + 1) + j + 1,
                   i * (n + 1) + j + 1] for i in range(n) for j in range(n)], np.int64)
    return X, q


def test_quad_corner_sj_and_tri_jacobians():
    # a unit square: every corner 1; a 60 deg rhombus: sin 60 deg; turned over against a given
    # normal: -1; a dart (one reflex corner) has that corner negative
    sq = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    assert np.allclose(quad_corner_sj(sq, np.array([[0, 1, 2, 3]])), 1.0)
    c, s_ = np.cos(np.pi / 3), np.sin(np.pi / 3)
    rh = np.array([[0, 0], [1, 0], [1 + c, s_], [c, s_]], float)
    assert np.allclose(quad_corner_sj(rh, np.array([[0, 1, 2, 3]])), s_)
    assert np.allclose(quad_corner_sj(sq, np.array([[0, 1, 2, 3]]), normal=(0, 0, -1)), -1.0)
    dart = np.array([[0, 0], [2, 0], [0.5, 0.5], [0, 2]], float)
    assert (quad_corner_sj(dart, np.array([[0, 1, 2, 3]]))[0, 2] < 0)
    # the derivative of an affine sheet map is its matrix, on every triangle
    v, f = _plane_grid(0.0, 4.0, 0.0, 3.0, 0.5)
    A = np.array([[2.0, 0.5], [-1.0, 3.0], [0.3, 0.2]])
    uv = v[:, :2] / 10.0
    J = _tri_jacobians(uv, uv @ A.T * 10.0, f)
    assert np.allclose(J, 10.0 * A[None])


def test_relax_face_in_disk_evens_a_grid_and_pulls_it():
    # flat sheet z = 0, [0, 10]^2, its "disk map" the scaled plane (any one-to-one 2D map);
    # a 10 x 10 face of 1 mm cells whose interior nodes are jittered by up to 0.3 mm
    v, f = _plane_grid(-0.5, 10.5, -0.5, 10.5, 0.25)
    lay = dict(v=v, f=f, uv_t=v[:, :2] / 20.0)
    X, q = _quad_grid(10, 1.0)
    rim = np.zeros(len(X), bool)
    rim[(X[:, 0] == 0) | (X[:, 0] == 10) | (X[:, 1] == 0) | (X[:, 1] == 10)] = True
    rng = np.random.default_rng(0)
    X1 = X.copy(); X1[~rim, :2] += rng.uniform(-0.3, 0.3, ((~rim).sum(), 2))
    uv0 = X1[:, :2] / 20.0
    assert quad_corner_sj(X1, q).min() < 0.8
    # the Laplacian's fixed point on a uniform grid with its rim held is the regular grid
    uv, info = relax_face_in_disk(lay, uv0, q, rim, 300, omega=0.5, guard=0.0)
    assert np.abs(uv * 20.0 - X[:, :2]).max() < 1e-3
    assert info["node_moves"] > 0
    # pulled (beta 1) to the regular grid shifted 0.5 mm in x: the interior ends there, in
    # steps of at most 0.1 mm (more than 5 sweeps needed)
    goal = X.copy(); goal[~rim, 0] += 0.5
    uvp, _ = relax_face_in_disk(lay, X[:, :2] / 20.0, q, rim, 4, omega=1.0, guard=-1.0,
                                pull=(goal, 1.0), max_step=0.1)
    assert np.abs(uvp * 20.0 - X[:, :2])[~rim, 0].max() < 0.4 + 1e-9
    uvp, _ = relax_face_in_disk(lay, X[:, :2] / 20.0, q, rim, 40, omega=1.0, guard=-1.0,
                                pull=(goal, 1.0), max_step=0.1)
    assert np.abs(uvp * 20.0 - goal[:, :2])[~rim].max() < 1e-6
    assert np.array_equal(uvp[rim], X[rim, :2] / 20.0)
    # a pull that would fold the face over its held rim (interior 1.5 mm past the right edge)
    # is refused where a quad would flip: no quad turns over in the disk
    far = X.copy(); far[~rim, 0] += 12.0
    uvf, _ = relax_face_in_disk(lay, X[:, :2] / 20.0, q, rim, 60, omega=1.0, guard=-1.0,
                                pull=(far, 1.0), max_step=0.3)
    assert quad_corner_sj(uvf, q, normal=(0, 0, 1)).min() > 0


def test_deep_pull_weights_ramp_with_the_rim_distance():
    X, q = _quad_grid(10, 1.0)
    depth = np.minimum.reduce([X[:, 0], 10 - X[:, 0], X[:, 1], 10 - X[:, 1]])
    w = deep_pull_weights(q, X, 0.8, (1, 4))
    assert np.allclose(w, 0.8 * np.clip((depth - 1) / 3, 0, 1))
    assert np.allclose(deep_pull_weights(q, X, 0.8, (0, 0)), 0.8)


if __name__ == "__main__":
    pytest.main([__file__, "-q"])


def test_peninsula_warning_names_what_was_left_out():
    from kneeprep.geometry.closed_femoral import CLOSED_PENINSULA_RADIUS, peninsula_warning
    none = dict(radius_mm=2.5, pieces_cut=0, area_cut_mm2=0.0)
    assert peninsula_warning({"peninsulas": none, "deep": {"peninsulas": none}}, "fc") is None
    assert peninsula_warning({}, "fc") is None  # the cut switched off: no entry at all
    msg = peninsula_warning({"peninsulas": dict(none, pieces_cut=3, area_cut_mm2=65.2),
                             "deep": {"peninsulas": dict(none, pieces_cut=2, area_cut_mm2=71.0)}},
                            "femoral_cartilage")
    assert msg.startswith("femoral_cartilage: ") and "3 of the articular part (65 mm^2)" in msg
    assert "2 of the deep part (71 mm^2)" in msg and f"{CLOSED_PENINSULA_RADIUS:g} mm" in msg

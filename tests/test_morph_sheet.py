"""Tests of the femoral-sheet helpers of kneeprep.geometry.morph (the sheet's deep surface, the
closed-target cut, sheet cleaning / opening) and of the ring option of templates.sheet_template."""
import numpy as np
import pytest

from kneeprep.errors import MeshError
from kneeprep.geometry import morph as M
from kneeprep.geometry import templates as T
from kneeprep.geometry.quality import hex_quality


def _cyl_sheet(r, th0, th1, z0, z1, n_th, n_z):
    """Triangulated cylinder sector of radius r around the z axis (outward normals)."""
    th = np.linspace(th0, th1, n_th + 1); z = np.linspace(z0, z1, n_z + 1)
    TH, Z = np.meshgrid(th, z)
    v = np.column_stack([r * np.cos(TH.ravel()), r * np.sin(TH.ravel()), Z.ravel()])
    i = np.arange(v.shape[0]).reshape(n_z + 1, n_th + 1)
    f = np.concatenate([np.stack([i[:-1, :-1], i[:-1, 1:], i[1:, 1:]], -1).reshape(-1, 3),
                        np.stack([i[:-1, :-1], i[1:, 1:], i[1:, :-1]], -1).reshape(-1, 3)])
    s = M.Surface(v, f)
    if np.mean((s.normals * s.centroid).sum(1)) < 0:  # outward = away from the axis
        s = M.Surface(v, f[:, ::-1])
    return s


def _grid(nx, ny, hx=1.0, hy=1.0, z=0.0):
    x = np.arange(nx + 1) * hx; y = np.arange(ny + 1) * hy
    X, Y = np.meshgrid(x, y)
    v = np.column_stack([X.ravel(), Y.ravel(), np.full(X.size, z)])
    i = np.arange(v.shape[0]).reshape(ny + 1, nx + 1)
    q = np.stack([i[:-1, :-1], i[:-1, 1:], i[1:, 1:], i[1:, :-1]], -1).reshape(-1, 4)
    return v, q


def _tris(q):
    return np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]])


def test_sheet_deep_points_on_concentric_cylinders():
    """Sheet = cylinder r = 12 over 90 deg, bone = cylinder r = 10 under its first 60 deg: the
    vertex normals are radial, so every deep point lies at r = 10 (on the bone where it is, at
    the constant thickness 2 extended past its end), and hit marks exactly the covered part."""
    sheet = _cyl_sheet(12.0, 0.0, np.pi / 2, 0.0, 10.0, 36, 10)
    bone = _cyl_sheet(10.0, -0.05, np.pi / 3, -2.0, 12.0, 60, 14)
    deep, hit = M.sheet_deep_points(sheet, bone)
    r = np.linalg.norm(deep[:, :2], axis=1)
    ang = np.arctan2(sheet.v[:, 1], sheet.v[:, 0])
    sag = 10.0 * (1 - np.cos(0.5 * (np.pi / 3 + 0.05) / 60))  # the bone's facets (chords)
    assert (r[hit] <= 10.0 + 1e-9).all() and (r[hit] >= 10.0 - sag - 1e-9).all()
    assert np.allclose(r, 10.0, atol=0.02)
    # deep point below the vertex along its normal: radial to within half a facet angle (the
    # vertex normal of a triangulated cylinder leans by less than that), same z
    assert np.allclose(np.arctan2(deep[:, 1], deep[:, 0]), ang, atol=0.5 * (np.pi / 2) / 36)
    assert np.allclose(deep[:, 2], sheet.v[:, 2], atol=1e-6)
    # covered: the bone lies under the vertex (up to the foot-point tolerance of
    # sheet_coverage: 2 mm x tan 26 deg ~ 1 mm = 0.08 rad past the bone's end at r 12)
    assert hit[ang < np.pi / 3 - 1e-6].all() and not hit[ang > np.pi / 3 + 0.1].any()
    # the volume is measured to the same points: annulus sector 90 deg x 10 mm, 10..12 mm
    exact = 0.5 * (12.0 ** 2 - 10.0 ** 2) * (np.pi / 2) * 10.0
    # (prisms along leaning vertex normals between two faceted cylinders: +0.23 % here)
    assert M.sheet_volume(sheet, bone) == pytest.approx(exact, rel=3e-3)


def test_sheet_deep_at_interpolates_the_deep_vertices():
    """A point at a sheet vertex gets that vertex's deep point; a point inside a triangle the
    barycentric mix of its three deep points."""
    v, q = _grid(4, 4)
    sheet = M.Surface(v, _tris(q))
    deep = v + np.array([0.0, 0.0, -1.0]) + 0.1 * v[:, :1]  # any field of deep points
    out = M._sheet_deep_at(sheet, deep, v[[0, 7, 24]])
    assert np.allclose(out, deep[[0, 7, 24]])
    f0 = sheet.f[5]
    lam = np.array([0.2, 0.3, 0.5])
    p = lam @ v[f0] + np.array([0.0, 0.0, 0.3])  # above the sheet: the closest point is inside
    assert np.allclose(M._sheet_deep_at(sheet, deep, p[None])[0], lam @ deep[f0])


def test_barycentric_recovers_and_clamps():
    rng = np.random.default_rng(3)
    a, b, c = (rng.normal(size=(50, 3)) for _ in range(3))
    lam = rng.dirichlet([1, 1, 1], size=50)
    q = lam[:, :1] * a + lam[:, 1:2] * b + lam[:, 2:] * c
    assert np.allclose(M._barycentric(q, a, b, c), lam)
    out = M._barycentric(a + 2.0 * (b - a), a, b, c)  # outside, beyond b
    assert (out >= 0).all() and np.allclose(out.sum(1), 1.0)


def test_clean_sheet_drops_a_bow_tie():
    """A 4 x 4 grid without the two cells (2, 1) and (1, 2): the cells (1, 1) and (2, 2) touch
    only at the vertex (2, 2), a bow-tie (four boundary edges); the cleaned sheet has none, is
    one piece and keeps every face not at that vertex."""
    v, q = _grid(4, 4)
    cells = [(i, j) for j in range(4) for i in range(4)]
    keep = [k for k, (i, j) in enumerate(cells) if (i, j) not in ((2, 1), (1, 2))]
    f = _tris(q[keep])
    s = M.Surface(v, f)
    be = s.boundary_edges()
    pinch = 2 + 5 * 2
    assert np.bincount(be.ravel(), minlength=len(v))[pinch] == 4
    c = M._clean_sheet(s)
    be2 = c.boundary_edges()
    assert np.bincount(be2.ravel(), minlength=len(c.v)).max() == 2
    at_pinch = (f == pinch).any(1)
    assert len(c.f) == (~at_pinch).sum()
    assert np.isclose(c.area, 14.0 - 0.5 * at_pinch.sum())


def test_sheet_opening_removes_a_peninsula_and_keeps_a_bay():
    """20 x 20 mm square (0.5 mm cells) with a 2 mm wide, 8 mm long peninsula on one side and a
    2 mm wide, 6 mm deep bay cut into the opposite side: the opening of radius 1.5 mm leaves the
    peninsula out, does not fill the bay, and keeps the square's inside."""
    v, q = _grid(56, 40, 0.5, 0.5)   # x 0..28, y 0..20
    c = v[q].mean(1)
    sq = c[:, 0] < 20.0
    pen = (c[:, 0] > 20.0) & (np.abs(c[:, 1] - 10.0) < 1.0)
    bay = (c[:, 0] < 6.0) & (np.abs(c[:, 1] - 10.0) < 1.0)
    s = M.Surface(v, _tris(q[(sq & ~bay) | pen]))
    o = M.sheet_opening(s, 1.5)
    oc = o.centroid
    # the peninsula is gone (but for a stub within the radius of the square's core)
    assert oc[:, 0].max() < 20.0 + 1.5 and s.centroid[:, 0].max() > 27.5
    assert not ((oc[:, 0] < 6.0) & (np.abs(oc[:, 1] - 10.0) < 1.0)).any()   # bay not filled
    inner = (oc[:, 0] > 3.0) & (oc[:, 0] < 17.0) & (oc[:, 1] > 3.0) & (oc[:, 1] < 17.0)
    assert inner.sum() == (((c[:, 0] > 3.0) & (c[:, 0] < 17.0) & (c[:, 1] > 3.0) & (c[:, 1] < 17.0)
                            & ~bay).sum() * 2)
    assert M.sheet_opening(s, 0.0) is s


def test_cut_closed_sheet_splits_a_labelled_box():
    """A closed 20 x 10 x 3 mm box (subdivided) labelled by normal: the sheet is its top, the
    deep surface its bottom (areas 200 mm^2); a box without a deep part is refused."""
    import trimesh
    m = trimesh.creation.box(extents=(20.0, 10.0, 3.0))
    for _ in range(3):
        m = m.subdivide()
    s = M.Surface(np.asarray(m.vertices), np.asarray(m.faces))
    parts = ["deep", "side", "articular"]
    nz = s.normals[:, 2]
    lab = np.where(nz > 0.9, 2, np.where(nz < -0.9, 0, 1))
    sheet, deep = M.cut_closed_sheet(s, lab, parts)
    assert sheet.area == pytest.approx(200.0) and deep.area == pytest.approx(200.0)
    assert np.allclose(sheet.v[:, 2], 1.5) and np.allclose(deep.v[:, 2], -1.5)
    with pytest.raises(MeshError, match="deep part"):
        M.cut_closed_sheet(s, np.where(lab == 0, 1, lab), parts)


RING = dict(radius=22.0, width_ml=70.0, arc_deg=250.0, thickness=2.5, n_arc=45, n_ml=27,
            n_layers=3, notch_ml=20.0, notch_arc_deg=140.0)


@pytest.mark.parametrize("n_ring,width", [(1, 2.2), (2, 3.0)])
def test_ring_sheet_has_no_grid_corner_on_its_rim(n_ring, width):
    """Ring option: valid elements; every rim node of the articular face is in exactly two
    articular quads (a grid corner would be in one); the outline keeps the sheet's width, arc
    and notch; the volume is the annular sector's less the notch, to the corner roundings."""
    t = T.sheet_template("f", **RING, n_ring=n_ring, ring_width=width)
    q = hex_quality(t.nodes, t.elements)
    assert (q["jacobian"] > 0).all() and q["scaled_jacobian"].min() > 0.5
    assert q["aspect_ratio"].max() < 6
    art = T.face_nodes(t.elements, t.surfaces["articular"])
    rim = np.intersect1d(t.node_sets["articular"], t.node_sets["side"])
    cnt = np.bincount(art.ravel(), minlength=len(t.nodes))
    assert (cnt[rim] == 2).all()
    assert np.abs(t.nodes[:, 2]).max() == pytest.approx(35.0)
    ang = np.rad2deg(np.arctan2(t.nodes[:, 1], t.nodes[:, 0]))
    ang = np.where(ang > 60.0 + 1e-6, ang - 360.0, ang)
    assert ang.max() == pytest.approx(60.0) and ang.min() == pytest.approx(-190.0)
    c = t.nodes[t.elements].mean(1)
    ca = np.rad2deg(np.arctan2(c[:, 1], c[:, 0])); ca = np.where(ca > 60.0, ca - 360.0, ca)
    assert not ((np.abs(c[:, 2]) < 9.0) & (ca < -51.0)).any()   # the notch stays open
    r1, r2 = 22.0, 24.5
    exact = 0.5 * (r2 ** 2 - r1 ** 2) * np.deg2rad(250.0 * 70.0 - 140.0 * 20.0)
    assert q["volume"].sum() == pytest.approx(exact, rel=0.01)
    # same boundary parts as the plain sheet, and a left-knee mirror stays valid
    assert set(t.face_parts) == {"articular", "deep", "side"}
    assert (hex_quality(t.mirrored().nodes, t.mirrored().elements)["jacobian"] > 0).all()


def test_ring_sheet_bad_parameters():
    with pytest.raises(MeshError, match="ring_width"):
        T.sheet_template("f", **RING, n_ring=1, ring_width=0.0)
    with pytest.raises(MeshError, match="ring_width"):
        T.sheet_template("f", **RING, n_ring=1, ring_width=2.0, trochlea_taper_ml=5.0)
    with pytest.raises(MeshError, match="leaves no core"):
        T.sheet_template("f", **RING, n_ring=1, ring_width=20.0)


def _square_rim(n_side, size=10.0):
    """Ordered rim points of a square (counter-clockwise), n_side points per side."""
    t = np.arange(n_side) / n_side * size
    z = np.zeros(n_side)
    sides = [np.column_stack([t, z, z]), np.column_stack([z + size, t, z]),
             np.column_stack([size - t, z + size, z]), np.column_stack([z, size - t, z])]
    return np.concatenate(sides)


def test_rim_correspondence_blend_and_corner_anchors():
    """A square rim (5 points per side) onto a circle loop around it.  blend = 1: the loop
    parameters are spaced like the rim's arc length (steps 1/20).  Corner anchors only: each
    corner goes to its closest loop point (on the diagonals: parameters k/4, the loop starting
    toward the corner (0, 0)), the side points evenly between them."""
    from kneeprep.geometry import param2d as P2
    rim = _square_rim(5)
    a = np.linspace(0, 2 * np.pi, 400, endpoint=False)
    loop = np.column_stack([5 + 8 * np.cos(a - 3 * np.pi / 4), 5 + 8 * np.sin(a - 3 * np.pi / 4),
                            np.zeros_like(a)])    # loop parameter 0 at the corner (0, 0)
    s1, _ = P2.rim_correspondence(rim, loop, blend=1.0)
    steps = np.diff(np.unwrap(2 * np.pi * s1)) / (2 * np.pi)
    assert np.allclose(steps, 1 / 20, atol=1e-9)
    corner = np.zeros(len(rim), bool); corner[::5] = True
    s2, info = P2.rim_correspondence(rim, loop, allowed=corner)
    assert np.allclose(np.sort(s2[corner]), np.arange(4) / 4, atol=1.5 / 400)
    steps2 = np.diff(np.unwrap(2 * np.pi * np.r_[s2, s2[0]])) / (2 * np.pi)
    assert np.allclose(steps2, 1 / 20, atol=1.5 / 400)
    with pytest.raises(ValueError, match="blend"):
        P2.rim_correspondence(rim, loop, blend=1.5)


def test_max_edge_of_a_box():
    """Longest edge of a 1 x 2 x 3 box and of a box with one node pulled out."""
    x = np.array([[0, 0, 0], [1, 0, 0], [1, 2, 0], [0, 2, 0],
                  [0, 0, 3], [1, 0, 3], [1, 2, 3], [0, 2, 3]], float)
    el = np.arange(8)[None]
    assert M._max_edge(x, el)[0] == pytest.approx(3.0)
    x2 = x.copy(); x2[6] = [1, 2, 7]   # the vertical edge 2-6 becomes 7 long
    assert M._max_edge(x2, el)[0] == pytest.approx(7.0)


def test_sheet_deep_points_snap_covered_puts_covered_vertices_on_the_bone():
    """Bone = the plate z = 0, 0 <= x, y <= 12; sheet = z = 1 for x <= 7 rising at slope 6
    (80.5 deg) to x = 8.5: the steep part's vertex normals point past the bone's end, so their
    rays miss it although the bone lies under them (closest point straight below: a foot
    point).  Without snapping their deep points follow the extended thickness (off the bone);
    with ``snap_covered`` every covered vertex's deep point is on the bone (z = 0), and the
    flat part is unchanged (there the rays meet the bone straight below, 1 mm down)."""
    bv, bq = _grid(24, 24, 0.5, 0.5)
    bone = M.Surface(bv, _tris(bq))
    sv, sq = _grid(30, 28, 0.25, 0.25)
    sv = sv + np.array([1.0, 1.0, 0.0])
    sv[:, 2] = 1.0 + 6.0 * np.clip(sv[:, 0] - 7.0, 0.0, None)
    sheet = M.Surface(sv, _tris(sq)[:, ::-1])  # normals up (away from the bone)
    cov = M.sheet_coverage(sheet, bone)[0]
    steep = sv[:, 0] > 7.3
    assert cov[steep].all()
    d0, k0 = M.sheet_deep_points(sheet, bone)
    d1, k1 = M.sheet_deep_points(sheet, bone, snap_covered=True)
    assert np.abs(d0[steep, 2]).max() > 0.5  # extended thickness: off the bone
    assert np.allclose(d1[cov, 2], 0.0, atol=1e-9) and k1[cov].all()
    flat = sv[:, 0] < 6.5
    assert np.allclose(d1[flat], d0[flat]) and np.allclose(d1[flat, 2], 0.0, atol=1e-9)
    # the reference volume follows the same deep points (the flat part: 1 mm x 6 x 7 mm^2 at
    # least; the snapped steep part only adds)
    assert M.sheet_volume(sheet, bone, snap_covered=True) > 6.0 * 7.0 * 1.0


def test_sheet_smoothing_operators_let_the_first_face_row_see_the_rim():
    """The shared smoothing operators give an articular face node next to the rim only its face
    neighbours, so one averaging sweep pulls the first row away from the rim; the sheet's
    operators add its rim neighbours (rows still averages: sum 1), leave every other row and
    the movable mask as they were, and on the template (even cells) the first row then barely
    moves."""
    t = T.sheet_template("f", **dict(RING, n_arc=20, n_ml=12), n_ring=2, ring_width=3.0)
    topo = M._Topo(t)
    ia, isd = topo.parts.index("articular"), topo.parts.index("side")
    art = topo.member[:, ia]; side = topo.member[:, isd]
    pr = M._Projector.__new__(M._Projector)
    ident = lambda x: (x,)  # noqa: E731
    pr.groups = {"top": (np.flatnonzero(art & ~side), ident),
                 "top_rim": (np.flatnonzero(art & side), ident)}
    M0, mv0 = M._smoothing_operators(topo, pr)
    M1, mv1 = M._sheet_smoothing_operators(topo, pr)
    assert np.array_equal(mv0, mv1)
    be = topo.bedges
    rimn = art & side; topn = art & ~side
    first = np.unique(np.r_[be[topn[be[:, 0]] & rimn[be[:, 1]], 0],
                            be[topn[be[:, 1]] & rimn[be[:, 0]], 1]])
    assert len(first) > 20
    A0, A1 = M0.toarray(), M1.toarray()
    assert np.allclose(A1[first].sum(1), 1.0)
    assert (A0[first][:, rimn] == 0).all() and (A1[first][:, rimn] > 0).any(1).all()
    other = np.setdiff1d(np.arange(topo.n), first)
    assert np.allclose(A0[other], A1[other])
    X = t.nodes
    d0 = np.linalg.norm(M0 @ X - X, axis=1)[first]
    d1 = np.linalg.norm(M1 @ X - X, axis=1)[first]
    assert d1.mean() < 0.5 * d0.mean()

"""Tests of kneeprep.geometry.plate_relax (in-plane relaxation of a plate's articular face on an
open articular sheet)."""
import numpy as np
import pytest

from kneeprep.geometry import morph as M
from kneeprep.geometry import plate_relax as R
from kneeprep.geometry.param2d import boundary_loop
from kneeprep.geometry.templates import load_template


def _disk_sheet(radius=12.0, n_r=24, n_t=120, z=lambda x, y: 0.0 * x, slit=None):
    """Triangulated disk (polar grid + centre fan) lifted by z(x, y); ``slit`` = (half-width,
    depth) cuts a narrow slit in from the rim at angle 0."""
    r = np.linspace(0.0, radius, n_r + 1)[1:]
    t = np.linspace(0.0, 2 * np.pi, n_t, endpoint=False)
    R_, T_ = np.meshgrid(r, t, indexing="ij")
    x = np.r_[0.0, (R_ * np.cos(T_)).ravel()]; y = np.r_[0.0, (R_ * np.sin(T_)).ravel()]
    v = np.column_stack([x, y, z(x, y)])
    idx = 1 + np.arange(n_r * n_t).reshape(n_r, n_t)
    f = [np.column_stack([np.zeros(n_t, int), idx[0], np.roll(idx[0], -1)])]
    for i in range(n_r - 1):
        a, b = idx[i], idx[i + 1]
        f.append(np.column_stack([a, b, np.roll(b, -1)]))
        f.append(np.column_stack([a, np.roll(b, -1), np.roll(a, -1)]))
    f = np.concatenate(f)
    if slit is not None:
        hw, depth = slit
        c = v[f].mean(1)
        cut = (np.abs(c[:, 1]) < hw) & (c[:, 0] > radius - depth)
        f = f[~cut]
    return M.Surface(v, f)


def test_plane_frame_of_a_tilted_plane():
    n = np.array([1.0, 2.0, 2.0]) / 3.0
    e1 = np.cross(n, [0, 0, 1.0]); e1 /= np.linalg.norm(e1); e2 = np.cross(n, e1)
    s = _disk_sheet(radius=5.0)
    v = s.v[:, :1] * e1 + s.v[:, 1:2] * e2 + np.array([3.0, -1.0, 7.0])
    c, B, nrm = R.plane_frame(v, s.f)
    assert abs(abs(nrm @ n) - 1.0) < 1e-12
    assert np.allclose(c, [3.0, -1.0, 7.0], atol=1e-9)
    assert np.allclose(B @ B.T, np.eye(2), atol=1e-12) and np.allclose(B @ nrm, 0, atol=1e-12)
    assert R.max_tilt_deg(v, s.f, nrm) < 1e-5


def _irregular_grid(m=8, seed=1):
    rng = np.random.default_rng(seed)
    w = np.linspace(0.0, 10.0, m + 1)
    A, B = np.meshgrid(w, w)
    uv = np.column_stack([A.ravel(), B.ravel()])
    i = np.arange((m + 1) ** 2).reshape(m + 1, m + 1)
    inner = np.zeros(len(uv), bool); inner[i[1:-1, 1:-1].ravel()] = True
    uv[inner] += rng.uniform(-0.3, 0.3, (inner.sum(), 2))
    q = np.stack([i[:-1, :-1], i[:-1, 1:], i[1:, 1:], i[1:, :-1]], -1).reshape(-1, 4)
    e = np.concatenate([q[:, [0, 1]], q[:, [1, 2]], q[:, [2, 3]], q[:, [3, 0]]])
    e = np.unique(np.sort(e, axis=1), axis=0)
    return uv, q, e, inner


def test_mean_value_weights_reproduce_the_layout():
    """Floater's mean value coordinates: positive, sum to 1 and reproduce every interior node
    of an irregular quad grid from its four edge neighbours."""
    uv, q, e, inner = _irregular_grid()
    W = R.mean_value_weights(uv, e)
    assert (W.data > 0).all()
    rows = np.asarray(W.sum(1)).ravel()
    assert np.allclose(rows[np.asarray((W != 0).sum(1)).ravel() > 0], 1.0)
    err = np.abs(W @ uv - uv)[inner]
    assert err.max() < 1e-12


def test_harmonic_fill_gives_the_affine_image():
    """With the rim moved by an affine map, the harmonic map with the layout's mean value
    weights puts every interior node at the affine image of its layout position."""
    uv, q, e, inner = _irregular_grid()
    W = R.mean_value_weights(uv, e)
    A = np.array([[1.7, 0.4], [-0.3, 0.8]]); b = np.array([2.0, -5.0])
    start = np.zeros_like(uv)
    start[~inner] = uv[~inner] @ A.T + b
    out = R.harmonic_fill(W, start, ~inner)
    assert np.abs(out - (uv @ A.T + b)).max() < 1e-10
    assert (R.quad_orientation(out, q) > 0).all()


def test_lift_to_sheet_lands_on_the_height_field():
    s = _disk_sheet(z=lambda x, y: 0.02 * (x ** 2 + y ** 2) + 0.1 * x)
    rng = np.random.default_rng(2)
    r = 10 * np.sqrt(rng.uniform(0, 1, 300)); t = rng.uniform(0, 2 * np.pi, 300)
    uv = np.column_stack([r * np.cos(t), r * np.sin(t)])
    pts, outside = R.lift_to_sheet(uv, s.v[:, :2], s.v, s.f)
    assert not outside.any()
    assert np.allclose(pts[:, :2], uv, atol=1e-9)  # straight up from the plane
    assert s.closest(pts, exact=True)[1].max() < 1e-9  # on the triangles
    # the chord error of the triangulated paraboloid is below 0.02 * h^2 (h = 0.5 mm cells)
    assert np.abs(pts[:, 2] - (0.02 * (r ** 2) + 0.1 * uv[:, 0])).max() < 0.02 * 0.5 ** 2 * 4


def test_sheet_rim_loop_cuts_a_narrow_slit():
    """A disk of radius 12 with a slit 0.5 mm wide and 5 mm deep: the rim curve bridges the
    slit (neck 1.5 mm) and is the circle (length 2 pi 12 up to the Gaussian shrink and the
    polygon); without the cut it runs 10 mm longer."""
    s = _disk_sheet(slit=(0.25, 5.0))
    loop, info = R.sheet_rim_loop(s, neck=1.5, sigma=0.5)
    assert info["cut_mm"] and info["cut_mm"][0] > 9.0
    assert abs(loop.length - 2 * np.pi * 12.0) < 0.2
    loop0, info0 = R.sheet_rim_loop(s, neck=0.0, sigma=0.5)
    assert loop0.length > loop.length + 8.0


def _template_face(name="lateral_tibial_cartilage"):
    t = load_template(name)
    topo = M._Topo(t)
    cols = M.template_columns(t.elements, len(t.nodes))
    T = cols[:, -1]
    pos = -np.ones(len(t.nodes), np.int64); pos[T] = np.arange(len(T))
    tq = topo.faces["articular"]
    e = np.concatenate([tq[:, [0, 1]], tq[:, [1, 2]], tq[:, [2, 3]], tq[:, [3, 0]]])
    e = np.unique(np.sort(e, axis=1), axis=0)
    order = pos[boundary_loop(tq, t.nodes)]
    return t.nodes[T], pos[e], pos[tq], order


def _edge_lengths(P, e):
    return np.linalg.norm(P[e[:, 0]] - P[e[:, 1]], axis=1)


def test_relax_undoes_a_stretched_layout():
    """The lateral tibial template's flat articular face with its interior swirled (each node
    turned about the centre by 0.6 sin(pi r / r_max) rad: in-plane edges up to 4x the
    template's), relaxed on a sheet that is the face's own outline: the rim nodes stay on the
    rim curve, no quad folds, and every node comes back to its template place (within the 0.05
    mm by which the order-keeping correspondence moves rim nodes along the polygon), every edge
    within 6 % of its template length."""
    X0, e, q, order = _template_face()
    c = X0.mean(0)
    tris = np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]])
    sheet = M.Surface(X0, tris)  # the face is the plane y = 2.5 (template frame)
    loop, _ = R.sheet_rim_loop(sheet, neck=1.0, sigma=0.0)
    d = X0 - c
    ang = np.arctan2(d[:, 2], d[:, 0]); rad = np.hypot(d[:, 0], d[:, 2])
    ang2 = ang + 0.6 * np.sin(np.pi * rad / rad.max())
    P = c + np.column_stack([rad * np.cos(ang2), d[:, 1], rad * np.sin(ang2)])
    P[order] = X0[order]
    L0 = _edge_lengths(X0, e)
    assert (_edge_lengths(P, e) / L0).max() > 4.0  # the stretched start
    out, info = R.relax_face_on_sheet(P, order, X0, e, q, sheet, loop, n_even=0)
    assert out is not None and info["n_folded"] == 0 and info["n_outside"] == 0
    assert loop.closest(out[order])[1].max() < 1e-9  # rim nodes on the rim curve
    assert np.abs(out - X0).max() < 0.06
    assert (_edge_lengths(out, e) / L0).max() < 1.06
    assert np.abs(out[:, 1] - X0[:, 1]).max() < 1e-9  # on the (flat) sheet


def test_relax_evening_spreads_bunched_rim_nodes():
    """Rim nodes bunched along the rim (their loop parameters squeezed toward one side) are
    spread by the arc-length evening: the spacing range narrows with the sweeps."""
    X0, e, q, order = _template_face()
    tris = np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]])
    sheet = M.Surface(X0, tris)
    loop, _ = R.sheet_rim_loop(sheet, neck=1.0, sigma=0.0)
    t = np.linspace(0, 1, len(order), endpoint=False)
    tb = t + 0.08 * np.sin(2 * np.pi * t)  # monotone (0.08 x 2 pi < 1)
    P = X0.copy(); P[order] = loop.point(tb)
    spans = []
    for n in (0, 20, 200):
        out, info = R.relax_face_on_sheet(P, order, X0, e, q, sheet, loop, n_even=n)
        sp = info["placement"]["spacing_mm"]
        spans.append(sp[2] / sp[0])
        assert info["n_folded"] == 0
    assert spans[0] > 2.0 and spans[0] > spans[1] > spans[2]


def test_relax_refuses_a_sheet_that_is_not_a_height_field():
    """A sheet folding over itself well inside its rim (a half cylinder wrapped past 180 deg)
    is not laid out in a plane: None and the reason."""
    X0, e, q, order = _template_face()
    th = np.linspace(-1.2 * np.pi / 2 - 0.6, 1.2 * np.pi / 2 + 0.6, 60)
    zz = np.linspace(-15, 15, 40)
    Th, Z = np.meshgrid(th, zz, indexing="ij")
    v = np.column_stack([(8 * np.sin(Th)).ravel(), (8 * np.cos(Th)).ravel(), Z.ravel()])
    i = np.arange(v.shape[0]).reshape(Th.shape)
    f = np.concatenate([np.stack([i[:-1, :-1], i[1:, :-1], i[1:, 1:]], -1).reshape(-1, 3),
                        np.stack([i[:-1, :-1], i[1:, 1:], i[:-1, 1:]], -1).reshape(-1, 3)])
    sheet = M.Surface(v, f)
    loop, _ = R.sheet_rim_loop(sheet, neck=0.0, sigma=0.0)
    out, info = R.relax_face_on_sheet(X0, order, X0, e, q, sheet, loop)
    assert out is None and "not a height field" in info["skipped"]


def _ramp_sheet(deg, rise=0.8):
    """Flat sheet (y = 2.5, x -20..20, z -16..16 mm) with a straight step of ``rise`` mm whose
    faces are tilted ``deg`` from +y across x = 0 (well inside the rim)."""
    run = rise / np.tan(np.radians(deg))
    xs = np.unique(np.r_[np.linspace(-20, 20, 81), run])
    zs = np.linspace(-16, 16, 65)
    X, Z = np.meshgrid(xs, zs, indexing="ij")
    v = np.column_stack([X.ravel(), (2.5 + rise * np.clip(X / run, 0.0, 1.0)).ravel(), Z.ravel()])
    i = np.arange(len(v)).reshape(X.shape)
    f = np.concatenate([np.stack([i[:-1, :-1], i[:-1, 1:], i[1:, 1:]], -1).reshape(-1, 3),
                        np.stack([i[:-1, :-1], i[1:, 1:], i[1:, :-1]], -1).reshape(-1, 3)])
    return M.Surface(v, f)


def test_relax_fold_tilt_is_the_height_field_test():
    """A steep step well inside the rim: its faces tilted 84 deg from the step's plane (82.9
    deg from the sheet's mean normal) are still a height field, so the face is laid out (no quad
    folded, every node on the sheet) although they are beyond ``max_tilt`` (80 deg: left out
    of the lift); with ``fold_tilt`` below their tilt, or a step of 87 deg (85.9 > 85), the
    sheet is refused."""
    X0, e, q, order = _template_face()
    s = _ramp_sheet(84.0)
    loop, _ = R.sheet_rim_loop(s, neck=0.0, sigma=0.0)
    out, info = R.relax_face_on_sheet(X0, order, X0, e, q, s, loop)
    assert 82.0 < info["tilt_deg"] < 84.0 and info["n_faces_tilted"] > 0
    assert out is not None and info["n_folded"] == 0
    assert s.closest(out, exact=True)[1].max() < 1e-6
    out, info = R.relax_face_on_sheet(X0, order, X0, e, q, s, loop, fold_tilt=82.0)
    assert out is None and "not a height field" in info["skipped"]
    s = _ramp_sheet(87.0)
    loop, _ = R.sheet_rim_loop(s, neck=0.0, sigma=0.0)
    out, info = R.relax_face_on_sheet(X0, order, X0, e, q, s, loop)
    assert out is None and info["tilt_deg"] > 85.0


def test_grade_rim_row_moves_the_first_row_only():
    uv, q, e, inner = _irregular_grid(m=6)
    i = np.arange(49).reshape(7, 7)
    rim = np.r_[i[0, :-1], i[:-1, -1], i[-1, ::-1][:-1], i[::-1, 0][:-1]]
    out = R._grade_rim_row(uv, e, rim, 0.5)
    row1 = np.zeros(49, bool); row1[i[1:-1, 1:-1].ravel()] = True
    row1[i[2:-2, 2:-2].ravel()] = False
    assert np.allclose(out[~row1], uv[~row1])
    # a row-1 node next to a single rim node is half-way between it and its old place
    k = i[1, 3]
    assert np.allclose(out[k], uv[i[0, 3]] + 0.5 * (uv[k] - uv[i[0, 3]]))


@pytest.mark.parametrize("bad", [{"open_plate_neck": -1.0}, {"open_plate_rim_cell": 0.0},
                                 {"open_plate_metric": -1}])
def test_bad_parameters_are_refused(bad):
    from pydantic import ValidationError

    from kneeprep.geometry.mesh_params import MeshParams
    with pytest.raises(ValidationError):
        MeshParams(**bad)


def test_face_region_and_inside_polygon():
    """The sheet faces inside a rim curve: a square curve of side 10 inside a disk of radius 12
    keeps the faces whose centroids are in the square (area 100 up to the cells along the
    square's sides: within 2 mm^2); points inside / outside an L-shaped polygon."""
    L = np.array([[0, 0], [4, 0], [4, 1], [1, 1], [1, 3], [0, 3]], float)
    p = np.array([[0.5, 0.5], [3.5, 0.5], [0.5, 2.5], [2.0, 2.0], [5.0, 0.5], [-0.1, 1.0]])
    assert R._inside_polygon(p, L, chunk=2).tolist() == [True, True, True, False, False, False]
    s = _disk_sheet(radius=12.0)
    from kneeprep.geometry.rimline import RimLoop
    t = np.linspace(0, 4, 400, endpoint=False)
    side = np.floor(t).astype(int); u = t - side
    corners = np.array([[-5, -5], [5, -5], [5, 5], [-5, 5], [-5, -5]], float)
    sq = corners[side] + u[:, None] * (corners[side + 1] - corners[side])
    loop = RimLoop(np.column_stack([sq, np.zeros(len(sq))]))
    reg = R.face_region(s, loop)
    c = reg.centroid
    assert (np.abs(c[:, :2]) <= 5.0 + 1e-9).all()
    assert abs(reg.area - 100.0) < 2.0  # cells of ~0.5 x 0.4 mm along 40 mm of sides


def test_thicken_loop_moves_the_curve_off_a_thin_spot():
    """A circular rim curve (r = 11 mm) on a flat disk sheet whose cartilage is 0.1 mm thick in
    a wedge |angle| < 0.3 rad beyond r = 10 mm (1 mm elsewhere): with t_min 0.5 the points over
    the wedge move inward to r just inside 10 mm (0.1 mm steps), the rest of the curve keeps its
    place exactly beyond the spreading window (+-0.5 mm running maximum, Gaussian truncated at
    4 sigma = 2 mm of arc), and no point is left thinner than t_min."""
    from kneeprep.geometry.rimline import RimLoop
    sheet = _disk_sheet(radius=12.0)

    def thickness(p):
        r = np.hypot(p[:, 0], p[:, 1]); a = np.arctan2(p[:, 1], p[:, 0])
        return np.where((r > 10.0) & (np.abs(a) < 0.3), 0.1, 1.0)
    n = int(round(2 * np.pi * 11.0 / 0.1))
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    loop = RimLoop(np.column_stack([11.0 * np.cos(ang), 11.0 * np.sin(ang), np.zeros(n)]))
    out, info = R.thicken_loop(loop, sheet, thickness, 0.5)
    a = np.arctan2(loop.pts[:, 1], loop.pts[:, 0])
    r_new = np.hypot(out.pts[:, 0], out.pts[:, 1])
    wedge = np.abs(a) < 0.3
    assert info["n_thin"] == int(wedge.sum()) and info["n_unresolved"] == 0
    assert info["max_shift_mm"] == pytest.approx(1.1, abs=0.05)
    assert np.all((r_new[wedge] > 9.85) & (r_new[wedge] <= 10.0 + 1e-9))
    assert thickness(out.pts).min() >= 0.5
    far = np.abs(a) > 0.3 + 2.6 / 11.0
    assert np.array_equal(out.pts[far], loop.pts[far])
    assert np.allclose(out.pts[:, 2], 0.0)  # on the sheet
    # nothing thin: the same curve back
    same, info2 = R.thicken_loop(loop, sheet, lambda p: np.ones(len(p)), 0.5)
    assert same is loop and info2["n_thin"] == 0
    with pytest.raises(ValueError, match="t_min"):
        R.thicken_loop(loop, sheet, thickness, 0.0)

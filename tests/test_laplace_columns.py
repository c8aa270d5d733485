"""kneeprep.geometry.laplace_columns: voxels by ray parity, the harmonic thickness field and its
field lines, against shapes whose answer is known (a slab: u linear through the thickness,
vertical field lines; a cylindrical shell: u = ln(r / a) / ln(b / a), radial field lines)."""
import numpy as np
import pytest
import trimesh

from kneeprep.geometry import laplace_columns as L
from kneeprep.geometry.morph import Surface

DEEP, TOP, SIDE = 0, 1, 2


def _surface(m: trimesh.Trimesh) -> Surface:
    return Surface(np.asarray(m.vertices, float), np.asarray(m.faces))


def _slab(t=2.0, w=10.0):
    m = trimesh.creation.box(extents=(w, w, t))
    m.apply_translation((w / 2, w / 2, t / 2))
    s = _surface(m)
    nz = s.normals[:, 2]
    lab = np.where(nz > 0.9, TOP, np.where(nz < -0.9, DEEP, SIDE))
    return s, lab


def _shell(a=3.0, b=6.0, height=8.0):
    m = trimesh.creation.annulus(r_min=a, r_max=b, height=height, sections=128)
    # triangles of a segmentation's size (the closest-face queries expect no long slivers)
    v, f = trimesh.remesh.subdivide_to_size(m.vertices, m.faces, max_edge=0.6)
    s = _surface(trimesh.Trimesh(v, f))
    c = s.centroid
    radial = (s.normals[:, :2] * c[:, :2]).sum(1) / np.linalg.norm(c[:, :2], axis=1)
    lab = np.where(radial > 0.9, TOP, np.where(radial < -0.9, DEEP, SIDE))
    return s, lab


def test_inside_mask_counts_the_volume_of_a_box_and_a_sphere():
    h = 0.25
    for m, vol in ((trimesh.creation.box(extents=(4.0, 3.0, 2.0)), 24.0),
                   (trimesh.creation.icosphere(subdivisions=4, radius=3.0),
                    4.0 / 3.0 * np.pi * 27.0)):
        v = np.asarray(m.vertices)
        origin = v.min(0) - 2 * h + h * np.array([0.1234567, 0.2718281, 0.3141592])
        shape = tuple(int(x) for x in np.ceil((v.max(0) + 2 * h - origin) / h) + 1)
        ins = L.inside_mask(v, np.asarray(m.faces), origin, h, shape)
        # a closed surface: the voxel count is the enclosed volume to within a voxel layer
        # over the surface (area x h / 2 is the bound of the staircase's mean error)
        assert abs(ins.sum() * h ** 3 - m.volume) < 0.5 * m.area * h * 0.5
        assert m.volume == pytest.approx(vol, rel=0.01)
        if vol == 24.0:  # the box's grid lines fall inside, exact count of centres
            assert ins.sum() * h ** 3 == pytest.approx(vol, rel=0.15)


def test_inside_mask_of_an_open_surface_leaves_odd_columns_outside():
    m = trimesh.creation.box(extents=(2.0, 2.0, 2.0))
    keep = m.face_normals[:, 2] < 0.9  # the top removed: every column through it has one crossing
    v = np.asarray(m.vertices)
    origin = np.array([-1.5, -1.5, -1.5]) + 0.0123
    ins = L.inside_mask(v, np.asarray(m.faces)[keep], origin, 0.2, (16, 16, 16))
    assert not ins.any()


def test_slab_field_is_linear_and_its_field_lines_vertical():
    s, lab = _slab()
    h = 0.2
    F = L.solve_field(s, lab, TOP, DEEP, h=h)
    assert F.info["cg_status"] == 0
    assert F.info["links"]["side"] > 0
    # inside voxels: u linear in z between the ghost planes (first-order boundary values: the
    # Dirichlet planes sit within one grid step of the faces z = 0 and z = 2)
    idx = np.argwhere(F.inside)
    z = F.origin[2] + h * idx[:, 2]
    u = F.u[F.inside]
    A = np.c_[z, np.ones_like(z)]
    coef, *_ = np.linalg.lstsq(A, u, rcond=None)
    assert np.abs(A @ coef - u).max() < 1e-4  # linear in z everywhere, also at the side walls
    assert 1.0 / coef[0] == pytest.approx(2.0, abs=2 * h)  # slope: 1 over the thickness
    # field lines from the top face run straight down (no flux through the side: also at the
    # walls) and end on the deep face
    rng = np.random.default_rng(0)
    P = np.c_[rng.uniform(0.3, 9.7, (40, 2)), np.full(40, 2.0)]
    P = np.vstack([P, [[0.05, 5.0, 2.0], [9.95, 9.95, 2.0]]])  # at the side walls too
    ends, paths, reached = L.trace_down(F, P)
    assert reached.all()
    assert np.abs(ends[:, :2] - P[:, :2]).max() < 1e-6
    assert np.all(ends[:, 2] < 2 * h)


def test_shell_field_is_logarithmic_and_its_field_lines_radial():
    a, b = 3.0, 6.0
    s, lab = _shell(a, b)
    h = 0.15
    F = L.solve_field(s, lab, TOP, DEEP, h=h)
    assert F.info["cg_status"] == 0
    for r in (3.75, 4.5, 5.25):
        th = np.linspace(0, 2 * np.pi, 24, endpoint=False)
        p = np.c_[r * np.cos(th), r * np.sin(th), np.zeros_like(th)]
        exact = np.log(r / a) / np.log(b / a)
        # the staircase boundary moves the Dirichlet surfaces by up to a grid step
        du = h / (np.log(b / a) * a)
        assert np.abs(F.value(p) - exact).max() < du
    # field lines from the outer face end at the same angle (and height) on the inner face
    th = np.linspace(0.1, 2 * np.pi, 16, endpoint=False)
    P = np.c_[b * np.cos(th), b * np.sin(th), np.linspace(-3.5, 3.5, 16)]
    ends, paths, reached = L.trace_down(F, P)
    assert reached.all()
    ang = np.angle(np.exp(1j * (np.arctan2(ends[:, 1], ends[:, 0]) - th)))
    # first order: the staircase boundary bends a line by up to a grid step or two near the
    # voxelised faces (worst 0.5 mm from the end wall); typically by a tenth of one
    assert np.abs(ang).max() * a < 2 * h
    assert np.median(np.abs(ang)) * a < 0.2 * h
    assert np.abs(ends[:, 2] - P[:, 2]).max() < 0.05
    r_end = np.linalg.norm(ends[:, :2], axis=1)
    assert np.all(r_end < a + 2 * h) and np.all(r_end > a - h)
    # the path is the radial segment: its length is b - a to within the stop level's gap
    lens = np.array([np.linalg.norm(np.diff(p_, axis=0), axis=1).sum() for p_ in paths])
    assert np.all(np.abs(lens + (r_end - a) - (b - a)) < 2 * h)
    # and the mid-level surface u = 0.5 is the cylinder r = sqrt(a b)
    mid = L.mid_surface(F)
    assert mid is not None
    rm = np.linalg.norm(mid.v[:, :2], axis=1)
    assert np.abs(rm - np.sqrt(a * b)).max() < 2 * h


def test_along_path_interpolates_by_arc_length():
    p = np.array([[0.0, 0, 0], [1, 0, 0], [1, 3, 0]])
    assert np.allclose(L.along_path(p, 0.0), p[0])
    assert np.allclose(L.along_path(p, 1.0), p[2])
    assert np.allclose(L.along_path(p, 0.5), [1.0, 1.0, 0.0])
    assert np.allclose(L.along_path(p[:1], 0.3), p[0])


def test_fit_bottom_puts_each_deep_node_at_its_field_line_end():
    """The column-fit hook on the shell: articular nodes on the outer face get deep nodes on
    the inner face along the radius (ends on the deep part: closest points of the line ends);
    the rim columns' ends go onto the deep rim line."""
    from types import SimpleNamespace
    from kneeprep.geometry.morph import Polyline
    a, b = 3.0, 6.0
    s, lab = _shell(a, b)
    F = L.solve_field(s, lab, TOP, DEEP, h=0.15)
    deep = s.subset(lab == DEEP)
    th = np.linspace(0.0, 2 * np.pi, 12, endpoint=False)
    P = np.c_[b * np.cos(th), b * np.sin(th), np.r_[np.linspace(-3.0, 3.0, 11), 3.9]]
    # a deep "rim line": the inner circle at z = 4 (the column at z = 3.9 is the rim column)
    ang = np.linspace(0, 2 * np.pi, 200, endpoint=False)
    c = np.c_[a * np.cos(ang), a * np.sin(ang), np.full(200, 4.0)]
    rim = Polyline(c, np.roll(c, -1, axis=0))
    rim_col = np.zeros(12, bool); rim_col[-1] = True
    cf = SimpleNamespace(laplace=dict(field=F), bot_surf=deep, bot_rim=rim, rim_col=rim_col)
    D = L.fit_bottom(cf, None, P)
    assert cf.laplace["reached"].all()
    r = np.linalg.norm(D[:, :2], axis=1)
    assert np.abs(r[:-1] - a).max() < 0.02  # on the inner face (a polygon of the cylinder)
    dang = np.angle(np.exp(1j * (np.arctan2(D[:, 1], D[:, 0]) - th)))
    assert np.abs(dang).max() * a < 2 * 0.15
    assert np.abs(D[:-1, 2] - P[:-1, 2]).max() < 0.1
    assert D[-1, 2] == pytest.approx(4.0) and r[-1] == pytest.approx(a, abs=0.01)

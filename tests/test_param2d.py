"""Tests of kneeprep.geometry.param2d (disk parametrisation used on open articular sheets)."""
import numpy as np

from kneeprep.geometry import morph as M
from kneeprep.geometry import param2d as P


def _grid_tris(n, size=10.0):
    u = np.linspace(0, size, n + 1)
    U, V = np.meshgrid(u, u)
    v = np.column_stack([U.ravel(), V.ravel(), np.zeros(U.size)])
    i = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    f = np.concatenate([np.stack([i[:-1, :-1], i[:-1, 1:], i[1:, 1:]], -1).reshape(-1, 3),
                        np.stack([i[:-1, :-1], i[1:, 1:], i[1:, :-1]], -1).reshape(-1, 3)])
    return v, f


def _grid_quads(m, lo, hi):
    w = np.linspace(lo, hi, m + 1)
    A, B = np.meshgrid(w, w)
    X = np.column_stack([A.ravel(), B.ravel(), np.zeros(A.size)])
    i = np.arange((m + 1) ** 2).reshape(m + 1, m + 1)
    q = np.stack([i[:-1, :-1], i[:-1, 1:], i[1:, 1:], i[1:, :-1]], -1).reshape(-1, 4)
    return X, q


def _quad_area_signs(Y, q):
    a = Y[q]
    return np.cross(a[:, 1] - a[:, 0], a[:, 3] - a[:, 0])[:, 2]


def test_disk_map_is_one_to_one_and_on_the_circle():
    v, f = _grid_tris(20)
    loop = P.boundary_loop(f, v)
    assert len(loop) == 80
    uv = P.disk_map(v, f, loop, P._cum_length(v[loop]))
    assert np.allclose(np.linalg.norm(uv[loop], axis=1), 1.0)
    a = uv[f]
    cr = np.cross(np.c_[a[:, 1] - a[:, 0], np.zeros(len(f))], np.c_[a[:, 2] - a[:, 0], np.zeros(len(f))])[:, 2]
    assert (cr > 0).all() or (cr < 0).all()  # no flipped triangle


def test_square_grid_fills_the_square_sheet():
    """A smaller grid registered inside a square sheet is spread over the whole sheet: its rim on
    the sheet boundary, corners (anchors) at the sheet's corners, no quad flipped, exactly on z=0."""
    v, f = _grid_tris(30)
    X, q = _grid_quads(8, 1.0, 9.0)
    Y, info = P.map_face_onto_sheet(v, f, X, q)
    assert info["n_anchors"] >= 0.9 * info["n_rim"]
    assert np.allclose(Y[:, 2], 0.0)
    assert np.allclose(Y[:, :2].min(0), 0.0, atol=1e-9) and np.allclose(Y[:, :2].max(0), 10.0)
    s = _quad_area_signs(Y, q)
    assert (s > 0).all()
    # a symmetric problem has a symmetric answer: the middle node goes to the middle
    assert np.allclose(Y[40, :2], [5.0, 5.0], atol=1e-6)


def test_sheet_with_a_hole_is_closed_for_the_map():
    v, f = _grid_tris(30)
    c = v[f].mean(1)
    keep = np.linalg.norm(c[:, :2] - 5.0, axis=1) > 1.5  # a round hole in the middle
    used, inv = np.unique(f[keep], return_inverse=True)
    v2, f2 = v[used], inv.reshape(-1, 3)
    V, F, n = P.fill_holes_fan(v2, f2)
    assert n == 1 and len(V) == len(v2) + 1
    e = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    _, cnt = np.unique(e, axis=0, return_counts=True)
    assert (cnt == 1).sum() == 120  # only the outer square boundary is left
    X, q = _grid_quads(10, 1.0, 9.0)
    Y, info = P.map_face_onto_sheet(v2, f2, X, q)
    assert info["n_holes_filled"] == 1
    assert (_quad_area_signs(Y, q) > 0).all()


def test_rim_correspondence_survives_a_reversed_loop():
    t = np.linspace(0, 1, 40, endpoint=False)
    loop = np.column_stack([np.cos(2 * np.pi * t), np.sin(2 * np.pi * t), 0 * t])[::-1]
    r = np.linspace(0, 1, 12, endpoint=False) + 0.01
    rim = 0.9 * np.column_stack([np.cos(2 * np.pi * r), np.sin(2 * np.pi * r), 0 * r])
    s, info = P.rim_correspondence(rim, loop)
    assert info["reversed"] and info["n_anchors"] == 12
    ang = np.angle(np.exp(2j * np.pi * s) * 1.0)
    # loop parameter s walks the reversed loop: angle = -2 pi s (+ start); differences match
    d = np.diff(np.unwrap(-ang))
    assert np.allclose(d, 2 * np.pi / 12, atol=2 * np.pi / 40)


def test_sheet_volume_and_coverage_with_extrapolated_thickness():
    """A 10 x 10 mm sheet 2 mm above a bone plane that covers only half of it: the covered half is
    found, and the volume counts the other half at the thickness extended from the covered one
    (analytic: 10 x 10 x 2 = 200 mm^3)."""
    v, f = _grid_tris(20)
    sheet = M.Surface(v + [0.0, 0.0, 2.0], f)
    bv, bf = _grid_tris(10, 10.0)
    bv = bv * [0.5, 1.0, 1.0]  # bone plane x in [0, 5]
    bone = M.Surface(bv, bf)
    cov, _, d = M.sheet_coverage(sheet, bone)
    # covered: the closest bone point is a foot point (offset within 26 deg of the normal), so
    # an overhang up to 2 mm x tan(26 deg) = 0.97 mm still counts as covered
    assert cov[sheet.v[:, 0] <= 5.0].all() and not cov[sheet.v[:, 0] > 6.0].any()
    assert np.allclose(d[sheet.v[:, 0] <= 5.0], 2.0)
    assert abs(M.sheet_volume(sheet, bone) - 200.0) < 1e-6


def test_smooth_density_keeps_an_even_correspondence_and_evens_an_alternating_one():
    k = 60
    t = np.arange(k) / k
    # an even correspondence (constant spacing ratio) is returned as it is, offset included
    s = (t + 0.3) % 1.0
    assert np.allclose(P.smooth_density(s, t, 4.0), s, atol=1e-12)
    assert np.array_equal(P.smooth_density(s, t, 0.0), s)
    # alternating spacing ratios 0.5 / 1.5: over a Gaussian of 4 segments the local mean ratio is
    # 1 (to the weight of the Gaussian's odd terms), so the spacing comes out nearly even
    inc = np.where(np.arange(k) % 2 == 0, 0.5, 1.5) / k
    s2 = (0.1 + np.r_[0.0, np.cumsum(inc)[:-1]]) % 1.0
    out = P.smooth_density(s2, t, 4.0)
    d = np.diff(np.r_[out, out[0] + 1.0]) % 1.0
    assert np.all(d > 0) and np.isclose(d.sum(), 1.0)
    assert np.abs(d * k - 1.0).max() < 1e-3
    # the mean offset s - t is kept: the result does not turn the loop
    lift = lambda x: np.unwrap(2 * np.pi * x) / (2 * np.pi)  # noqa: E731
    assert abs(np.mean(lift(out) - t) - np.mean(lift(s2) - t)) < 1e-12


def test_smooth_density_keeps_the_cyclic_order_of_a_random_correspondence():
    rng = np.random.default_rng(3)
    k = 80
    t = np.cumsum(rng.uniform(0.2, 1.0, k)); t = (t - t[0]) / (t[-1] + 0.5)
    s = np.cumsum(rng.uniform(0.01, 1.0, k)); s = (s / (s[-1] + 0.3) + 0.7) % 1.0
    out = P.smooth_density(s, t, 3.0)
    d = np.diff(np.r_[out, out[0] + 1.0]) % 1.0
    assert np.all(d > 0) and np.isclose(d.sum(), 1.0)


def test_smooth_correspondence_keeps_an_even_map_and_spreads_one_point():
    k = 200
    t = np.arange(k) / k
    # a map with constant spacing (lifted, any offset) is its own convolution
    out = t + 0.3
    assert np.allclose(P.smooth_correspondence(t, out, 8.0 / k), out, atol=1e-12)
    assert np.array_equal(P.smooth_correspondence(t, out, 0.0), out)
    # one point moved by delta is a hat of height delta and area delta / k in the residual;
    # a Gaussian of 8 segments spreads it: every point moves at most delta / (8 sqrt(2 pi))
    delta = 0.2 / k
    bumped = out.copy(); bumped[50] += delta
    d = P.smooth_correspondence(t, bumped, 8.0 / k) - P.smooth_correspondence(t, out, 8.0 / k)
    bound = delta / (8.0 * np.sqrt(2 * np.pi))
    assert d.max() <= bound * 1.01 and d.max() > 0.95 * bound and d.min() >= -1e-12
    assert abs(d.sum() - delta) < 1e-3 * delta  # the hat's area is kept


def test_smooth_correspondence_keeps_the_cyclic_order_of_a_random_map():
    rng = np.random.default_rng(5)
    k = 120
    t = np.cumsum(rng.uniform(0.2, 1.0, k)); t = (t - t[0]) / (t[-1] + 0.5)
    # a monotone map with long flat stretches and jumps (anchors crowded, then a gap)
    inc = np.where(rng.uniform(size=k) < 0.3, rng.uniform(0.5, 3.0, k), 1e-4)
    out = 0.4 + np.r_[0.0, np.cumsum(inc)[:-1]] / inc.sum()
    for sigma in (1.0 / k, 8.0 / k, 30.0 / k):
        r = P.smooth_correspondence(t, out, sigma)
        assert np.all(np.diff(r) > 0) and r[-1] < r[0] + 1.0


def test_smooth_loop_shrinks_a_circle_by_the_gaussian_factor():
    R, n, sigma = 10.0, 720, 1.0
    a = 2 * np.pi * np.arange(n) / n
    loop = np.column_stack([R * np.cos(a), R * np.sin(a), np.full(n, 3.0)])
    sm = P.smooth_loop(loop, sigma)
    # the Gaussian mean of a circle's points over arc length: radius R exp(-sigma^2 / 2 R^2),
    # each vertex at its own angle and height
    r = np.linalg.norm(sm[:, :2], axis=1)
    assert np.allclose(r, R * np.exp(-0.5 * (sigma / R) ** 2), atol=1e-4)
    da = np.angle(np.exp(1j * (np.arctan2(sm[:, 1], sm[:, 0]) - a)))
    assert np.abs(da).max() < 1e-9
    assert np.allclose(sm[:, 2], 3.0)
    assert P.smooth_loop(loop, 0.0) is loop


def test_loop_sigma_anchors_rim_points_through_a_stair_stepped_loop():
    # a square loop of side 20 with 0.5 mm stair steps on one side (a label map's outline), the
    # rim points 0.3 mm inside the smooth square: with the loop smoothed (2 mm) the rim points'
    # closest points no longer jump between the teeth, so more of them keep the cyclic order
    def side(p0, p1, m):
        return p0 + np.outer(np.arange(m) / m, p1 - p0)
    c = [np.array(x, float) for x in ((0, 0, 0), (20, 0, 0), (20, 20, 0), (0, 20, 0))]
    loop = np.concatenate([side(c[i], c[(i + 1) % 4], 200) for i in range(4)])
    steps = (np.arange(200) // 5) % 2 == 0
    loop[:200][steps, 1] -= 0.5           # teeth on the first side
    rim = np.concatenate([side(c[i], c[(i + 1) % 4], 40) for i in range(4)])
    rim[:, :2] = 10 + 0.97 * (rim[:, :2] - 10)
    _, i0 = P.rim_correspondence(rim, loop)
    s2, i2 = P.rim_correspondence(rim, loop, loop_sigma=2.0)
    assert i2["n_anchors"] == len(rim) and i2["n_anchors"] >= i0["n_anchors"]
    lift = np.unwrap(2 * np.pi * s2) / (2 * np.pi)
    g = np.diff(lift)
    assert np.all(np.sign(g) == np.sign(g[0]))


def test_metric_relax_evens_the_3d_lengths_of_a_chain_on_a_conformal_sheet():
    """The sheet is the conformal image w = exp(z) of a strip (scale factor e^x): a chain of
    points along y = 0 between fixed ends, evenly spaced in the map, has 3D spacings growing
    like e^x; the metric re-solve gives the map spacing ~ e^-x, i.e. even 3D spacings
    (e^x_i evenly spaced between e^-1 and e)."""
    nx, ny = 200, 10
    x = np.linspace(-1.0, 1.0, nx + 1); y = np.linspace(-0.2, 0.2, ny + 1)
    Xg, Yg = np.meshgrid(x, y)
    uv_t = np.column_stack([Xg.ravel(), Yg.ravel()])
    i = np.arange(uv_t.shape[0]).reshape(ny + 1, nx + 1)
    f = np.concatenate([np.stack([i[:-1, :-1], i[:-1, 1:], i[1:, 1:]], -1).reshape(-1, 3),
                        np.stack([i[:-1, :-1], i[1:, 1:], i[1:, :-1]], -1).reshape(-1, 3)])
    e = np.exp(uv_t[:, 0])
    sheet_v = np.column_stack([e * np.cos(uv_t[:, 1]), e * np.sin(uv_t[:, 1]),
                               np.zeros(len(uv_t))])
    m = 20
    uv_q = np.column_stack([np.linspace(-0.999, 0.999, m + 1), np.zeros(m + 1)])
    edges = np.column_stack([np.arange(m), np.arange(1, m + 1)])
    fixed = np.zeros(m + 1, bool); fixed[[0, -1]] = True
    L0 = np.diff(np.exp(uv_q[:, 0]))
    assert L0.max() / L0.min() > 6.0  # e^(2 x 0.999 x 20 / 21)
    out = P.metric_relax(uv_t, sheet_v, f, uv_q, edges, fixed, 10)
    assert np.allclose(out[fixed], uv_q[fixed]) and np.allclose(out[:, 1], 0.0, atol=1e-12)
    L = np.diff(np.exp(out[:, 0]))
    assert np.all(L > 0)
    # even to the discretisation: the scale factor is constant per sheet triangle (dx = 0.01)
    assert L.max() / L.min() < 1.02
    # no iterations: unchanged
    assert np.array_equal(P.metric_relax(uv_t, sheet_v, f, uv_q, edges, fixed, 0), uv_q)

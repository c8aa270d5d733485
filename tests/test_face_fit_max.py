"""Worst-sample face fit (kneeprep.geometry.face_fit_max)."""
import numpy as np
import pytest

from kneeprep.geometry.face_fit_max import face_samples_weights, fit_faces_max


def _block(nx=3, ny=3):
    """nx x ny x 1 unit hexes, z = 0..1; returns nodes, elements, top quads (outward +z)."""
    g = np.stack(np.meshgrid(np.arange(nx + 1.0), np.arange(ny + 1.0), [0.0, 1.0],
                             indexing="ij"), -1)
    idx = np.arange(g[..., 0].size).reshape(g.shape[:3])
    X = g.reshape(-1, 3)
    el, top = [], []
    for i in range(nx):
        for j in range(ny):
            b = [idx[i, j, 0], idx[i + 1, j, 0], idx[i + 1, j + 1, 0], idx[i, j + 1, 0]]
            t = [idx[i, j, 1], idx[i + 1, j, 1], idx[i + 1, j + 1, 1], idx[i, j + 1, 1]]
            el.append(b + t); top.append(t)
    return X, np.array(el), np.array(top), idx


def _plane(z0):
    return lambda P: (np.column_stack([P[:, 0], P[:, 1], np.full(len(P), z0)]),)


def test_sample_weights_are_bilinear():
    N = face_samples_weights(5)
    assert N.shape == (25, 4)
    np.testing.assert_allclose(N.sum(1), 1.0)
    corners = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0.0]])
    # parameters (u, v) reproduced by the weights (linear precision)
    s = np.linspace(0, 1, 5); u, v = (a.ravel() for a in np.meshgrid(s, s))
    np.testing.assert_allclose(N @ corners, np.column_stack([u, v, 0 * u]), atol=1e-15)
    with pytest.raises(ValueError):
        face_samples_weights(1)


def test_raised_node_comes_back_onto_a_plane():
    """One top node 0.45 mm above the plane target z = 1: its faces' worst sample (the node
    itself) is 0.45 mm off; the fit moves it back (0.1 mm per sweep); its neighbours (whose
    faces hold the bad samples too) move a little and end on the plane as well."""
    X, el, top, idx = _block()
    k = idx[1, 1, 1]
    X[k, 2] += 0.45
    Y, info = fit_faces_max(X, el, [(top, _plane(1.0))], n_iter=10, d_from=0.05, guard=0.0)
    assert info["max_before"] == pytest.approx(0.45)
    assert info["max_after"] < 0.06
    assert abs(Y[k, 2] - 1.0) < 0.06
    other = np.setdiff1d(np.arange(len(X)), [k])
    assert np.abs(Y[other] - X[other]).max() < 0.1
    topn = np.unique(top)
    assert np.abs(Y[topn, 2] - 1.0).max() < 0.06
    np.testing.assert_array_equal(Y[np.setdiff1d(np.arange(len(X)), topn)],
                                  X[np.setdiff1d(np.arange(len(X)), topn)])


def test_nothing_moves_below_d_from_or_when_guarded():
    X, el, top, idx = _block()
    k = idx[1, 1, 1]
    X[k, 2] += 0.2
    Y, info = fit_faces_max(X, el, [(top, _plane(1.0))], n_iter=5, d_from=0.3)
    np.testing.assert_array_equal(Y, X)
    assert info["nodes_moved"] == 0
    # a target far below: reaching it would flatten the unit cube to 0.02 mm (aspect-ratio
    # guard 2: the cube may not get thinner than 0.5 mm)
    X2, el2, top2, _ = _block(1, 1)
    Y2, info2 = fit_faces_max(X2, el2, [(top2, _plane(0.02))], n_iter=20, d_from=0.0,
                              max_step=0.5, ar_guard=2.0)
    assert Y2[np.unique(top2), 2].min() >= 0.5 - 1e-12
    assert info2["max_after"] >= 0.48 - 1e-12


def test_no_face_gets_worse_past_d_from():
    """A step target (z = 1 for x < 1.5, z = 0.4 beyond): the nodes over the step edge cannot
    lower the far side's distance without raising the near side's; every face's worst sample
    ends no larger than before (or below d_from)."""
    X, el, top, _ = _block()
    fn = lambda P: (np.column_stack([P[:, 0], P[:, 1], np.where(P[:, 0] < 1.5, 1.0, 0.4)]),)  # noqa
    N = face_samples_weights(5)

    def qmax(Y):
        P = np.einsum("sc,qcd->qsd", N, Y[top])
        return np.linalg.norm(P - fn(P.reshape(-1, 3))[0].reshape(P.shape), axis=2).max(1)
    before = qmax(X)
    Y, info = fit_faces_max(X, el, [(top, fn)], n_iter=20, d_from=0.1, guard=0.0,
                            ar_guard=1e9)
    after = qmax(Y)
    assert np.all((after <= before + 1e-9) | (after <= 0.1))
    assert info["max_after"] < info["max_before"]


def test_bad_parameters():
    X, el, top, _ = _block(1, 1)
    with pytest.raises(ValueError, match="p >= 2"):
        fit_faces_max(X, el, [(top, _plane(1.0))], p=1.0)
    with pytest.raises(ValueError):
        fit_faces_max(X, el, [(top, _plane(1.0))], max_step=0.0)


# ------------------------------------------------------------------ refine_max_distance
from kneeprep.geometry.face_fit_max import refine_max_distance, refine_max_distance_of  # noqa: E402


def _grid_surface(f, lo=-2.0, hi=5.0, n=71):
    """Triangulated height field z = f(x, y) on [lo, hi]^2 (a morph.Surface)."""
    from kneeprep.geometry.morph import Surface
    s = np.linspace(lo, hi, n)
    x, y = np.meshgrid(s, s, indexing="ij")
    v = np.column_stack([x.ravel(), y.ravel(), f(x.ravel(), y.ravel())])
    i = np.arange(n * n).reshape(n, n)
    a, b, c, d = i[:-1, :-1].ravel(), i[1:, :-1].ravel(), i[1:, 1:].ravel(), i[:-1, 1:].ravel()
    return Surface(v, np.concatenate([np.column_stack([a, b, c]), np.column_stack([a, c, d])]))


def _measure(Y, quads, surf, n=5):
    N = face_samples_weights(n)
    P = np.einsum("sc,qcd->qsd", N, Y[quads]).reshape(-1, 3)
    return surf.closest(P, exact=True)[1].max()


def test_refine_takes_a_raised_node_back_and_keeps_quality():
    from kneeprep.geometry.morph import _scaled_jacobian
    X, el, top, idx = _block()
    k = idx[1, 1, 1]
    X[k, 2] += 0.45
    plane = _grid_surface(lambda x, y: np.ones_like(x))
    fn = lambda P: plane.closest(P, exact=True)  # noqa: E731
    sj0 = _scaled_jacobian(X, el)
    Y, info = refine_max_distance(X, el, [(top, fn)], n_iter=10, d_from=0.05)
    assert info["max_before"] == pytest.approx(0.45, abs=1e-9)
    assert info["max_after"] <= 0.05 + 1e-9
    assert _measure(Y, top, plane) == pytest.approx(info["max_after"], abs=1e-9)
    sj = _scaled_jacobian(Y, el)
    assert np.all((sj >= np.minimum(sj0, 0.5) - 1e-12) | (sj >= sj0 - 1e-9))
    bottom = np.setdiff1d(np.arange(len(X)), np.unique(top))
    np.testing.assert_array_equal(Y[bottom], X[bottom])  # only boundary nodes of the set move


def test_refine_reaches_a_lip_narrower_than_a_face():
    """A ridge z = 1 + 0.45 exp(-((x - 1.5) / 0.25)^2) across the middle of a 3 x 3 top face of
    unit cells: the faces over the ridge cannot bend; nodes move so that the largest distance
    falls, never rises, and every element keeps its guard."""
    from kneeprep.geometry.morph import _scaled_jacobian
    X, el, top, _ = _block()
    ridge = _grid_surface(lambda x, y: 1 + 0.45 * np.exp(-((x - 1.5) / 0.25) ** 2),
                           lo=-0.5, hi=3.5, n=81)
    fn = lambda P: ridge.closest(P, exact=True)  # noqa: E731
    before = _measure(X, top, ridge)
    Y, info = refine_max_distance(X, el, [(top, fn)], n_iter=10, d_from=0.1)
    after = _measure(Y, top, ridge)
    assert before == pytest.approx(info["max_before"])
    assert after == pytest.approx(info["max_after"])
    assert after < 0.8 * before
    sj0, sj = _scaled_jacobian(X, el), _scaled_jacobian(Y, el)
    assert np.all((sj >= np.minimum(sj0, 0.5) - 1e-12) | (sj >= sj0 - 1e-9))
    assert sj.min() > 0


def test_refine_of_skips_far_meshes_and_close_ones():
    from kneeprep.geometry.mesh_params import MeshParams
    X, el, top, idx = _block()
    plane = _grid_surface(lambda x, y: np.ones_like(x))
    p = MeshParams()
    Xf = X.copy(); Xf[idx[1, 1, 1], 2] += 1.5  # 1.5 mm > 2 x 0.5 mm: not this step's case
    Y, info = refine_max_distance_of(Xf, el, [(top, plane)], p)
    np.testing.assert_array_equal(Y, Xf)
    assert "max_max_distance" in info["skipped"]
    Xc = X.copy(); Xc[idx[1, 1, 1], 2] += 0.3  # below 0.8 x 0.5 mm: nothing to do
    Y, info = refine_max_distance_of(Xc, el, [(top, plane)], p)
    np.testing.assert_array_equal(Y, Xc)
    assert info["skipped"]
    Xm = X.copy(); Xm[idx[1, 1, 1], 2] += 0.6
    Y, info = refine_max_distance_of(Xm, el, [(top, plane)], p)
    assert info["skipped"] is None and info["max_after"] <= 0.4 + 1e-9


def test_refine_bad_parameters():
    X, el, top, _ = _block(1, 1)
    with pytest.raises(ValueError):
        refine_max_distance(X, el, [(top, _plane(1.0))], steps=())
    with pytest.raises(ValueError):
        refine_max_distance(X, el, [(top, _plane(1.0))], d_from=-1)


# ------------------------------------------------------------------ per-node candidate sets
from kneeprep.geometry.face_fit_max import closest_among, local_candidates  # noqa: E402


def _uneven_sphere():
    """A unit-radius-10 icosphere with one corner of it coarsened: triangles of very different
    sizes (the case where a fixed nearest-centroid count is not exact)."""
    import trimesh
    from kneeprep.geometry.morph import Surface
    m = trimesh.creation.icosphere(subdivisions=3, radius=10.0)
    keep = m.triangles_center[:, 2] < 6.0
    top = trimesh.creation.icosphere(subdivisions=1, radius=10.0)
    v = np.concatenate([m.vertices, top.vertices])
    f = np.concatenate([m.faces[keep], top.faces[top.triangles_center[:, 2] >= 6.0] + len(m.vertices)])
    return Surface(v, f)


def _brute(surf, P):
    """Closest distances over every triangle (independent of any candidate search)."""
    return closest_among(surf, np.arange(len(surf.f)), P)[1]


def test_local_candidates_give_the_exact_closest_points():
    surf = _uneven_sphere()
    rng = np.random.default_rng(3)
    for centre in ([0.0, 0.0, 10.5], [0.0, 9.0, 5.5], [7.0, 7.0, 0.0], [0.0, 0.0, 0.0]):
        pts = np.asarray(centre) + rng.uniform(-1.5, 1.5, (6, 3))
        cand, c, R = local_candidates(surf, pts)
        assert len(cand) < len(surf.f) or np.allclose(centre, 0)
        lo, hi = pts.min(0), pts.max(0)
        P = lo + rng.uniform(0, 1, (400, 3)) * (hi - lo)  # anywhere in the bounding box
        d_loc = closest_among(surf, cand, P)[1]
        np.testing.assert_allclose(d_loc, _brute(surf, P), rtol=0, atol=1e-12)
        np.testing.assert_allclose(d_loc, surf.closest(P, exact=True)[1], rtol=0, atol=1e-12)
        # the ball holds the box: every corner of it within R of c
        corners = np.array([[a, b, e] for a in (lo[0], hi[0]) for b in (lo[1], hi[1])
                            for e in (lo[2], hi[2])])
        assert np.linalg.norm(corners - c, axis=1).max() <= R + 1e-12


def test_closest_among_on_a_known_triangle():
    from kneeprep.geometry.morph import Surface
    s = Surface(np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]]), np.array([[0, 1, 2]]))
    P = np.array([[0.2, 0.2, 0.5], [2.0, 0.0, 0.0], [-1.0, -1.0, 0.0]])
    q, d, f = closest_among(s, np.array([0]), P)
    np.testing.assert_allclose(q, [[0.2, 0.2, 0.0], [1.0, 0, 0], [0, 0, 0]], atol=1e-15)
    np.testing.assert_allclose(d, [0.5, 1.0, np.sqrt(2.0)], atol=1e-15)
    # no candidates: nothing found (infinite distance)
    assert np.isinf(closest_among(s, np.zeros(0, np.int64), P)[1]).all()


def test_refine_with_a_surface_moves_exactly_as_with_its_exact_function():
    X, el, top, _ = _block()
    ridge = _grid_surface(lambda x, y: 1 + 0.45 * np.exp(-((x - 1.5) / 0.25) ** 2),
                           lo=-0.5, hi=3.5, n=81)
    fn = lambda P: ridge.closest(P, exact=True)  # noqa: E731
    Y1, i1 = refine_max_distance(X, el, [(top, fn)], n_iter=10, d_from=0.1)
    Y2, i2 = refine_max_distance(X, el, [(top, ridge)], n_iter=10, d_from=0.1)
    np.testing.assert_array_equal(Y1, Y2)
    assert i1 == i2 and i2["moves"] > 0


# ------------------------------------------------------------------ 1st-percentile budget
from kneeprep.geometry.face_fit_max import p1_allowance  # noqa: E402


@pytest.mark.parametrize("m", [1, 50, 100, 101, 150, 1152, 1408, 1512, 1536, 3160])
def test_p1_allowance_is_what_the_quantile_allows(m):
    """p1_allowance(m) is the largest count c of values below t = 0.5 for which
    np.quantile(., 0.01) (the report's 1st percentile, linear interpolation) is >= t whatever
    the values: with c values far below (0) and the rest at t exactly, it is >= t for
    c <= p1_allowance(m) and < t for one more."""
    a = p1_allowance(m)
    for c in range(0, min(m, a + 1) + 1):
        v = np.r_[np.zeros(c), np.full(m - c, 0.5)]
        assert (np.quantile(v, 0.01) >= 0.5) == (c <= a), (m, c, a)
        rng = np.random.default_rng(c)  # any values: still >= t up to the allowance
        w = np.r_[rng.uniform(0, 0.5, c), rng.uniform(0.5, 1, m - c)]
        if c <= a:
            assert np.quantile(w, 0.01) >= 0.5
    assert p1_allowance(1408) == 14 and p1_allowance(1536) == 15


def test_refine_budget_lets_elements_cross_the_guard_within_the_count_and_floor():
    """Guard 0.95 binds on the ridge case: with no budget no element goes below 0.95; with
    below_max = 0 the same moves (nothing starts below); with 4 at most 4 elements end below
    0.95, none below the floor 0.9, and the largest distance still never grows."""
    from kneeprep.geometry.morph import _scaled_jacobian
    X, el, top, _ = _block()
    ridge = _grid_surface(lambda x, y: 1 + 0.45 * np.exp(-((x - 1.5) / 0.25) ** 2),
                           lo=-0.5, hi=3.5, n=81)
    Y0, i0 = refine_max_distance(X, el, [(top, ridge)], n_iter=10, d_from=0.1, guard=0.95)
    assert _scaled_jacobian(Y0, el).min() >= 0.95 - 1e-12
    Yz, iz = refine_max_distance(X, el, [(top, ridge)], n_iter=10, d_from=0.1, guard=0.95,
                                 below_max=0, sj_floor=0.9)
    np.testing.assert_array_equal(Yz, Y0)
    Y4, i4 = refine_max_distance(X, el, [(top, ridge)], n_iter=10, d_from=0.1, guard=0.95,
                                 below_max=4, sj_floor=0.9)
    sj = _scaled_jacobian(Y4, el)
    assert 0 < (sj < 0.95).sum() <= 4 and i4["n_below_guard"] == (sj < 0.95).sum()
    assert sj.min() >= 0.9 - 1e-12
    assert i4["max_after"] < i4["max_before"]
    assert _measure(Y4, top, ridge) == pytest.approx(i4["max_after"], abs=1e-12)


# ------------------------------------------------------------------ refine_quality
from kneeprep.geometry.face_fit_max import refine_quality  # noqa: E402


def _face_max(Y, quads, surf, n=5):
    N = face_samples_weights(n)
    P = np.einsum("sc,qcd->qsd", N, Y[quads])
    return surf.closest(P.reshape(-1, 3), exact=True)[1].reshape(len(quads), -1).max(1)


def test_refine_quality_unshears_a_cube_within_the_distance_cap():
    """A unit cube whose top corner is slid 0.8 along x and y on the top plane z = 1 (SJ below
    0.5) gets its quality back; the top face stays within d_cap of the plane."""
    from kneeprep.geometry.morph import _scaled_jacobian
    X, el, top, idx = _block(1, 1)
    k = idx[1, 1, 1]
    X[k, 0] += 0.8; X[k, 1] += 0.8
    plane = _grid_surface(lambda x, y: np.ones_like(x), lo=-1.0, hi=3.0, n=41)
    sj0 = _scaled_jacobian(X, el)
    assert sj0[0] < 0.5
    Y, info = refine_quality(X, el, [(top, plane)], d_cap=0.05, n_iter=20)
    sj = _scaled_jacobian(Y, el)
    assert sj[0] > 0.5 and info["below_after"] == 0 and info["below_before"] == 1
    assert info["sj_min_after"] == pytest.approx(sj.min())
    assert _face_max(Y, top, plane).max() <= 0.05 + 1e-12


def test_refine_quality_keeps_its_guards():
    """A 3 x 3 block with jittered nodes, its top faces measured against z = 1: the minimum
    never falls, no element at >= 0.5 drops below 0.5, none below 0.5 gets worse, no face
    ends farther than max(d_cap, its distance before), no aspect ratio passes max(its, 10)."""
    from kneeprep.geometry.morph import _scaled_jacobian, aspect_ratios
    X, el, top, idx = _block()
    rng = np.random.default_rng(7)
    X = X + rng.normal(0, 0.3, X.shape)
    plane = _grid_surface(lambda x, y: np.ones_like(x), lo=-1.5, hi=4.5, n=61)
    sj0, ar0 = _scaled_jacobian(X, el), aspect_ratios(X, el)
    f0 = _face_max(X, top, plane)
    assert (sj0 < 0.5).any()
    Y, info = refine_quality(X, el, [(top, plane)], d_cap=0.3, n_iter=6)
    sj, ar = _scaled_jacobian(Y, el), aspect_ratios(Y, el)
    assert info["moves"] > 0 and sj.min() > sj0.min()
    assert np.all((sj >= np.minimum(sj0, 0.5) - 1e-12))
    assert (sj < 0.5).sum() <= (sj0 < 0.5).sum()
    assert np.all(_face_max(Y, top, plane) <= np.maximum(0.3, f0) + 1e-12)
    assert np.all((ar <= np.maximum(ar0, 10.0) + 1e-9))


def test_refine_quality_bad_parameters():
    X, el, top, _ = _block(1, 1)
    with pytest.raises(ValueError):
        refine_quality(X, el, [], h_steps=())
    with pytest.raises(ValueError):
        refine_quality(X, el, [], d_cap=-0.1)


def test_refine_quality_of_skips_far_meshes():
    from kneeprep.geometry.face_fit_max import refine_quality_of
    from kneeprep.geometry.mesh_params import MeshParams
    X, el, top, idx = _block(1, 1)
    k = idx[1, 1, 1]
    X[k, 0] += 0.8; X[k, 1] += 0.8
    plane = _grid_surface(lambda x, y: np.ones_like(x), lo=-1.0, hi=3.0, n=41)
    Xf = X.copy(); Xf[:, 2] += 1.2  # the top face 1.2 mm > 2 x 0.5 mm off: skipped
    Y, info = refine_quality_of(Xf, el, [(top, plane)], MeshParams())
    np.testing.assert_array_equal(Y, Xf)
    assert "max_max_distance" in info["skipped"]
    Y, info = refine_quality_of(X, el, [(top, plane)], MeshParams(quality_fit_distance=0.05))
    assert info["skipped"] is None and info["below_after"] == 0


def test_meniscus_gate_lets_both_steps_act_on_a_mesh_up_to_1_5_mm_off():
    """A node 1.2 mm off a plane: skipped with the default 2 x 0.5 mm gate, refined with
    ``upto`` = MAX_FIT_UPTO_MENISCUS (3 x 0.5 mm; S6-H7), which morph passes for menisci."""
    from kneeprep.geometry import face_fit_max as ffm
    from kneeprep.geometry.mesh_params import MeshParams
    from kneeprep.geometry.morph import _fit_gate
    X, el, top, idx = _block()
    plane = _grid_surface(lambda x, y: np.ones_like(x))
    p = MeshParams()
    Xf = X.copy(); Xf[idx[1, 1, 1], 2] += 1.2
    Y, info = refine_max_distance_of(Xf, el, [(top, plane)], p)
    np.testing.assert_array_equal(Y, Xf)
    assert "2.0 x max_max_distance" in info["skipped"]
    Y, info = refine_max_distance_of(Xf, el, [(top, plane)], p, upto=ffm.MAX_FIT_UPTO_MENISCUS)
    assert info["skipped"] is None and info["max_before"] == pytest.approx(1.2)
    # 6 sweeps of at most 0.12 + 0.04 mm toward the plane: the raised node comes down
    assert info["max_after"] < 1.2 - 0.5 and _measure(Y, top, plane) == pytest.approx(
        info["max_after"])
    Y, info = ffm.refine_quality_of(Xf, el, [(top, plane)], p, upto=1.0)
    assert "1.0 x max_max_distance" in info["skipped"]
    Y, info = ffm.refine_quality_of(Xf, el, [(top, plane)], p, upto=3.0)
    assert info["skipped"] is None
    with pytest.raises(ValueError, match="upto"):
        refine_max_distance_of(Xf, el, [(top, plane)], p, upto=0.0)
    with pytest.raises(ValueError, match="upto"):
        ffm.refine_quality_of(Xf, el, [(top, plane)], p, upto=-1.0)
    assert _fit_gate("meniscus") == ffm.MAX_FIT_UPTO_MENISCUS == 3.0
    assert _fit_gate("plate") is None and _fit_gate("sheet") is None


def test_closed_patellar_path_widens_the_gate_of_the_searches(monkeypatch):
    """On the closed patellar path the searches get closed_patellar.FIT_UPTO (3 x 0.5 mm;
    S12-G): the node 1.2 mm off, skipped by the generic gate, is refined; 0 gives the generic
    gate back; the flag is ignored for menisci (their own gate)."""
    from kneeprep.geometry import closed_patellar
    from kneeprep.geometry.mesh_params import MeshParams
    from kneeprep.geometry.morph import _fit_gate
    X, el, top, idx = _block()
    plane = _grid_surface(lambda x, y: np.ones_like(x))
    Xf = X.copy(); Xf[idx[1, 1, 1], 2] += 1.2
    gate = _fit_gate("plate", patellar_closed=True)
    assert gate == closed_patellar.FIT_UPTO == 3.0
    Y, info = refine_max_distance_of(Xf, el, [(top, plane)], MeshParams(), upto=gate)
    assert info["skipped"] is None and info["max_after"] < 1.2 - 0.5
    monkeypatch.setattr(closed_patellar, "FIT_UPTO", 0.0)
    assert _fit_gate("plate", patellar_closed=True) is None
    Y, info = refine_max_distance_of(Xf, el, [(top, plane)], MeshParams(),
                                     upto=_fit_gate("plate", patellar_closed=True))
    assert "2.0 x max_max_distance" in info["skipped"]
    monkeypatch.setattr(closed_patellar, "FIT_UPTO", 4.0)
    assert _fit_gate("meniscus", patellar_closed=True) == 3.0


def test_ball_candidates_equal_the_full_scan():
    """The tree search gives exactly the triangles a test of every triangle gives (mixed sizes:
    a fine grid plus a few long slivers, so the largest radius is far above the median)."""
    from kneeprep.geometry.face_fit_max import ball_candidates
    from kneeprep.geometry.morph import Surface
    rng = np.random.default_rng(3)
    g = np.stack(np.meshgrid(np.arange(30.0), np.arange(30.0), indexing="ij"), -1).reshape(-1, 2)
    v = np.c_[g, 0.2 * np.sin(g[:, 0] / 4)]
    idx = np.arange(900).reshape(30, 30)
    f = np.concatenate([np.c_[idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()],
                        np.c_[idx[:-1, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()]])
    f = np.concatenate([f, [[0, 899, 29], [870, 29, 450]]])  # two slivers across the grid
    s = Surface(v + rng.normal(0, 0.01, v.shape), f)
    for _ in range(50):
        c = rng.uniform(-5, 35, 3); reach = rng.uniform(0.0, 6.0)
        gap = np.linalg.norm(s.centroid - c, axis=1) - s.radius
        full = np.flatnonzero(gap <= reach * (1 + 1e-9) + 1e-9)
        cand, g2 = ball_candidates(s, c, reach)
        assert np.array_equal(cand, full) and np.array_equal(g2, gap[full])
    assert 1682 in ball_candidates(s, np.array([15.0, 15.0, 0.0]), 0.5)[0]  # a sliver reaches it


def test_aspect_fit_outside_the_closed_patellar_path_is_for_menisci(monkeypatch):
    """Outside the closed patellar path (its own finishes, closed_patellar.FINISH_AR_FIT) the
    aspect-ratio search runs for menisci only, and not with face_fit_max.MENISCUS_AR_FIT off."""
    from kneeprep.geometry import face_fit_max as ffm
    from kneeprep.geometry.morph import _aspect_fit_applies
    assert _aspect_fit_applies("meniscus")
    assert not _aspect_fit_applies("plate") and not _aspect_fit_applies("sheet")
    monkeypatch.setattr(ffm, "MENISCUS_AR_FIT", False)
    assert not _aspect_fit_applies("meniscus")


def test_best_finish_keeps_the_fewest_unmet_and_stops_when_all_are_met():
    """closed_patellar.best_finish (S13-A) on a toy finish whose result is its variant: the
    second finish runs only while the first leaves targets unmet, replaces it only with fewer
    unmet (ties keep the first), and the report lists what ran."""
    from kneeprep.geometry.closed_patellar import FINISH_AR_FIT, best_finish
    assert FINISH_AR_FIT == (True, False)
    calls = []

    def finish(X, v):
        calls.append(v)
        return X + (1 if v else 2), dict(v=v)

    def unmet_by(table):
        return lambda Y: table[int(Y[0])]
    X = np.zeros(1)
    # the first meets everything: the second never runs
    Y, info, rep = best_finish(finish, X, (True, False), unmet_by({1: set(), 2: set()}))
    assert calls == [True] and Y[0] == 1 and rep == dict(variants=[dict(ar_fit=True, unmet=[])],
                                                         kept=0)
    # the second leaves fewer unmet: it is kept
    calls.clear()
    Y, info, rep = best_finish(finish, X, (True, False),
                               unmet_by({1: {"aspect_ratio", "volume"}, 2: {"volume"}}))
    assert calls == [True, False] and Y[0] == 2 and info == dict(v=False) and rep["kept"] == 1
    assert rep["variants"][0]["unmet"] == ["aspect_ratio", "volume"]
    # as many unmet: the first is kept
    Y, info, rep = best_finish(finish, X, (True, False),
                               unmet_by({1: {"aspect_ratio"}, 2: {"volume"}}))
    assert Y[0] == 1 and rep["kept"] == 0 and len(rep["variants"]) == 2

"""Aspect-ratio refinement of the meniscus meshes (kneeprep.geometry.face_fit_max.refine_aspect,
refine_aspect_of; S9-H1)."""
import numpy as np
import pytest

from hexgrid import block, hexes
from kneeprep.geometry.face_fit_max import face_samples_weights, refine_aspect, refine_aspect_of
from kneeprep.geometry.morph import Surface, _scaled_jacobian, aspect_ratios


def _thin_row(w=0.08):
    """Three unit hexes in a row along x, the middle one only ``w`` wide (AR 1 / w)."""
    X, G = block(nc=3, nr=1, nh=1, dx=1.0, dz=1.0, dy=1.0)
    X[G[:, :, 2].ravel(), 0] = 1.0 + w
    X[G[:, :, 3].ravel(), 0] = 2.0 + w
    return X, G, hexes(G)


def _plane_y0(lo=-1.0, hi=4.0, n=26):
    """The plane y = 0 (the block's bottom, k = 0), triangulated."""
    s = np.linspace(lo, hi, n)
    x, z = np.meshgrid(s, s, indexing="ij")
    v = np.column_stack([x.ravel(), np.zeros(x.size), z.ravel()])
    i = np.arange(n * n).reshape(n, n)
    a, b, c, d = i[:-1, :-1].ravel(), i[1:, :-1].ravel(), i[1:, 1:].ravel(), i[:-1, 1:].ravel()
    return Surface(v, np.concatenate([np.column_stack([a, b, c]), np.column_stack([a, c, d])]))


def _bottom(G):
    """Quads of the block's bottom (k = 0)."""
    return np.array([[G[0, 0, i], G[0, 0, i + 1], G[0, 1, i + 1], G[0, 1, i]]
                     for i in range(G.shape[2] - 1)])


def _face_max(Y, quads, surf, n=5):
    N = face_samples_weights(n)
    P = np.einsum("sc,qcd->qsd", N, Y[quads])
    return surf.closest(P.reshape(-1, 3), exact=True)[1].reshape(len(quads), -1).max(1)


def test_thin_element_widened_below_the_threshold():
    """The 0.08-wide middle hex (AR 12.5) ends at or below ar_from; the largest AR never
    grows, no element drops below SJ min(its own, 0.5), the report's figures are the mesh's."""
    X, G, el = _thin_row()
    ar0 = aspect_ratios(X, el)
    assert ar0.max() == pytest.approx(12.5)
    Y, info = refine_aspect(X, el, [], ar_from=9.5, n_iter=50)
    ar, sj = aspect_ratios(Y, el), _scaled_jacobian(Y, el)
    assert ar.max() <= 9.5 and info["above_before"] == 1 and info["above_after"] == 0
    assert info["ar_max_before"] == pytest.approx(12.5)
    assert info["ar_max_after"] == pytest.approx(ar.max())
    assert sj.min() >= 0.5 and info["moves"] > 0


def test_plateau_of_four_equal_short_edges_is_left():
    """Four equally short parallel edges: no single node move lowers the element's AR (its
    shortest edge stays), only the edges' shortfall; the search still gets off the plateau."""
    X, G, el = _thin_row(0.12)
    Y, info = refine_aspect(X, el, [], ar_from=5.0, n_iter=80)
    assert aspect_ratios(Y, el).max() <= 5.0 + 1e-9


def test_distance_cap_holds_for_measured_faces():
    """The bottom faces measured against the plane y = 0: no bottom face ends farther than
    d_cap from it, whatever the AR gain."""
    X, G, el = _thin_row()
    plane = _plane_y0()
    bq = _bottom(G)
    for cap in (0.0, 0.02):
        Y, info = refine_aspect(X, el, [(bq, plane)], ar_from=9.5, d_cap=cap, n_iter=50)
        assert _face_max(Y, bq, plane).max() <= cap + 1e-12
        assert aspect_ratios(Y, el).max() <= 12.5 + 1e-9


def test_nothing_above_the_threshold_moves_nothing():
    X, G, el = _thin_row(0.5)  # AR 2
    Y, info = refine_aspect(X, el, [], ar_from=9.5)
    np.testing.assert_array_equal(Y, X)
    assert info["moves"] == 0 and info["above_before"] == 0


def test_guard_against_a_sheared_neighbour():
    """Every element keeps SJ >= min(its own, guard); with guard 1 on a block of unit cubes no
    move may shear any of them, so the thin element is only widened along its own axis (or
    left)."""
    X, G, el = _thin_row()
    Y, _ = refine_aspect(X, el, [], ar_from=9.5, guard=1.0, n_iter=50)
    sj0, sj = _scaled_jacobian(X, el), _scaled_jacobian(Y, el)
    assert np.all(sj >= np.minimum(sj0, 1.0) - 1e-9)


def test_budget_lets_elements_cross_the_guard_within_the_count_and_floor():
    """With below_max, elements may end below the guard, at most below_max of them and none
    under sj_floor."""
    X, G, el = _thin_row()
    Y, info = refine_aspect(X, el, [], ar_from=9.5, guard=0.99, below_max=1, sj_floor=0.6,
                            n_iter=50)
    sj = _scaled_jacobian(Y, el)
    assert (sj < 0.99).sum() <= 1 and sj.min() >= 0.6 - 1e-12
    assert info["n_below_guard"] == (sj < 0.99).sum()


def test_bad_parameters():
    X, G, el = _thin_row()
    with pytest.raises(ValueError):
        refine_aspect(X, el, [], ar_from=0.5)
    with pytest.raises(ValueError):
        refine_aspect(X, el, [], h_steps=(), short_steps=())
    with pytest.raises(ValueError):
        refine_aspect(X, el, [], d_cap=-1.0)


def test_refine_aspect_of_threshold_and_gate():
    """refine_aspect_of: skipped with no element above MENISCUS_AR_FROM x max_aspect_ratio,
    and (like the quality search) when the mesh is far off its measured faces; otherwise the
    thin element ends at or below the threshold."""
    from kneeprep.geometry import face_fit_max as ffm
    from kneeprep.geometry.mesh_params import MeshParams
    X, G, el = _thin_row()
    plane = _plane_y0()
    bq = _bottom(G)
    p = MeshParams()
    Y, info = refine_aspect_of(X, el, [(bq, plane)], p.model_copy(
        update=dict(max_aspect_ratio=20.0)))
    assert info["skipped"] == "no element above the threshold"
    np.testing.assert_array_equal(Y, X)
    Xf = X.copy(); Xf[:, 1] += 1.2  # bottom 1.2 mm off: > 2 x 0.5 mm
    Y, info = refine_aspect_of(Xf, el, [(bq, plane)], p, upto=2.0)
    assert "max_max_distance" in info["skipped"]
    Y, info = refine_aspect_of(X, el, [(bq, plane)], p)
    assert info["skipped"] is None
    assert aspect_ratios(Y, el).max() <= ffm.MENISCUS_AR_FROM * p.max_aspect_ratio + 1e-9

"""Inner rim of the meniscus mesh moved to where it is h_rim high (kneeprep.geometry.meniscus_rim)."""
import numpy as np
import pytest

from kneeprep.errors import MeshError
from kneeprep.geometry.meniscus_fit import meniscus_grid
from kneeprep.geometry.meniscus_rim import lift_inner_rim, respace_station, station_of_elements
from kneeprep.geometry.templates import face_nodes, meniscus_template


def _wedge_station(nr=8, nh=4, a=0.2, b=0.5):
    """Station grid (nh+1, nr+1, 3): radial columns at x = j mm, bottom z = 0, top
    z = a + b x (a planar wedge), nodes evenly up each column."""
    x = np.arange(nr + 1, dtype=float)
    w = np.linspace(0, 1, nh + 1)[:, None]
    P = np.zeros((nh + 1, nr + 1, 3))
    P[..., 0] = x[None, :]
    P[..., 2] = w * (a + b * x)[None, :]
    return P


def test_respace_station_on_a_planar_wedge():
    P = _wedge_station()
    new, u = respace_station(P, 0.6, 1.0)
    # height 0.2 + 0.5 x reaches 0.6 at x = 0.8 (column index 0.8)
    assert u == pytest.approx(0.8, abs=1e-12)
    un = 0.8 + (8 - 0.8) * np.arange(9) / 8
    np.testing.assert_allclose(new[-1, :, 0], un, atol=1e-12)
    np.testing.assert_allclose(new[-1, :, 2], 0.2 + 0.5 * un, atol=1e-12)   # top on the wedge
    np.testing.assert_allclose(new[0, :, 2], 0.0, atol=1e-12)               # bottom on z = 0
    assert new[-1, 0, 2] - new[0, 0, 2] == pytest.approx(0.6, abs=1e-12)
    np.testing.assert_allclose(new[:, -1], P[:, -1], atol=1e-12)            # periphery kept
    np.testing.assert_allclose(np.diff(new[:, 0, 2]), 0.15, atol=1e-12)     # even inner column


def test_respace_station_leaves_a_high_rim_and_caps_the_shift():
    P = _wedge_station(a=0.7)
    new, u = respace_station(P, 0.6, 1.0)
    assert u == 0.0 and new is P
    # nowhere 3 mm high within reach: shift capped at max_shift
    new, u = respace_station(_wedge_station(b=0.1), 3.0, 0.5)
    assert u == 0.5
    np.testing.assert_allclose(new[-1, 0, 0], 0.5, atol=1e-12)


class _Proj:
    """Projector stand-in: groups keyed like kneeprep.geometry.morph._Projector's."""

    def __init__(self, t):
        parts = list(t.face_parts)
        mem = np.zeros((len(t.nodes), len(parts)), bool)
        for k, p in enumerate(parts):
            mem[np.unique(face_nodes(t.elements, t.surfaces[p])), k] = True
        keys = {}
        for i in np.flatnonzero(mem.any(1)):
            keys.setdefault("+".join(parts[k] for k in np.flatnonzero(mem[i])), []).append(i)
        ident = lambda P: (np.asarray(P, float),)  # noqa: E731
        self.groups = {k: (np.array(v), ident) for k, v in keys.items()}


def _thin_template():
    return meniscus_template("m", radius_outer=16.0, width=6.5, height_outer=6.0,
                             height_inner=0.2, arc_deg=270.0, n_circ=20, n_radial=8, n_height=4)


def test_lift_inner_rim_on_a_thin_template():
    t = _thin_template()
    G = meniscus_grid(t)
    X0 = t.nodes.copy()
    X, pr, info = lift_inner_rim(X0, G, _Proj(t), t.elements, h_rim=0.6)
    # the template's stations are planar wedges: inner height 0.2, next column 0.2 + 5.8 / 8
    u = 0.4 / (5.8 / 8)
    assert info["stations_moved"] == 21 and info["stations_guarded_back"] == 0
    np.testing.assert_allclose(info["shift_columns"], u, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(X[G[4, 0]] - X[G[0, 0]], axis=1), 0.6, atol=1e-9)
    exp_top = X0[G[4, 0]] + u * (X0[G[4, 1]] - X0[G[4, 0]])
    np.testing.assert_allclose(X[G[4, 0]], exp_top, atol=1e-9)
    np.testing.assert_allclose(X[G[:, 8].ravel()], X0[G[:, 8].ravel()], atol=1e-12)  # periphery
    # re-targeted groups: inner-rim nodes onto the moved inner face, edges onto the rim lines
    for key, (idx, fn) in pr.groups.items():
        q = fn(X[idx])[0]
        assert np.abs(q - X[idx]).max() < 1e-9, key
        if "inner_rim" in key:
            far = X[idx] + np.array([0.0, 5.0, 0.0])  # 5 mm above: pulled back onto the rim
            assert np.linalg.norm(fn(far)[0] - X[idx], axis=1).max() < 6.0
    wall = info["face_surfaces"]["inner_rim"]
    d = wall.closest(X[G[:, 0].ravel()], exact=True)[1]
    assert d.max() < 1e-9
    # the input is not modified
    np.testing.assert_array_equal(X0, t.nodes)


def test_lift_inner_rim_leaves_a_high_rim_alone():
    t = meniscus_template("m", radius_outer=16.0, width=6.5, height_outer=6.0, height_inner=1.2,
                          arc_deg=270.0, n_circ=20, n_radial=8, n_height=4)
    G = meniscus_grid(t)
    X, pr, info = lift_inner_rim(t.nodes, G, _Proj(t), t.elements, h_rim=0.6)
    assert info["stations_moved"] == 0
    np.testing.assert_array_equal(X, t.nodes)
    # the inner rim is still re-targeted onto its own face: points pushed 0.5 mm toward the arc
    # centre (off the rim, into the opening) come back onto the rim face (the stand-in
    # projector was the identity)
    idx, fn = pr.groups["inner_rim"]
    inward = -X[idx]; inward[:, 1] = 0
    inward /= np.linalg.norm(inward, axis=1, keepdims=True)
    pushed = X[idx] + 0.5 * inward
    q = fn(pushed)[0]
    assert info["face_surfaces"]["inner_rim"].closest(q, exact=True)[1].max() < 1e-9
    assert np.linalg.norm(q - pushed, axis=1).min() > 0.3


def test_lift_inner_rim_guard_puts_a_spoiling_station_back():
    from kneeprep.geometry.morph import _scaled_jacobian
    t = _thin_template()
    G = meniscus_grid(t)
    X0 = t.nodes.copy()
    # station 10's top node of column j = 1 displaced along the arc by 1.5 station spacings:
    # re-spacing that station drags the top of its inner rim along the arc and shears the
    # j = 0 elements next to it
    X0[G[4, 1, 10]] += 1.5 * (X0[G[4, 1, 11]] - X0[G[4, 1, 10]])
    sj0 = _scaled_jacobian(X0, t.elements)
    Xn, _, info_n = lift_inner_rim(X0, G, _Proj(t), t.elements, h_rim=0.6, guard=None)
    Xg, _, info_g = lift_inner_rim(X0, G, _Proj(t), t.elements, h_rim=0.6, guard=0.5)
    sjn = _scaled_jacobian(Xn, t.elements); sjg = _scaled_jacobian(Xg, t.elements)
    assert info_n["stations_guarded_back"] == 0
    assert ((sjn < np.minimum(sj0, 0.5)) & (sjn < sj0 - 1e-9)).any()   # unguarded: spoiled
    assert not ((sjg < np.minimum(sj0, 0.5)) & (sjg < sj0 - 1e-9)).any()
    assert info_g["stations_guarded_back"] >= 1 and info_g["shift_columns"][10] == 0.0
    np.testing.assert_array_equal(Xg[G[:, :, 10].ravel()], X0[G[:, :, 10].ravel()])
    assert info_g["stations_moved"] >= 15  # the others keep their re-spacing


def test_bad_input():
    t = _thin_template()
    G = meniscus_grid(t)
    with pytest.raises(ValueError, match="h_rim"):
        lift_inner_rim(t.nodes, G, _Proj(t), t.elements, h_rim=0.0)
    with pytest.raises(ValueError, match="max_shift"):
        lift_inner_rim(t.nodes, G, _Proj(t), t.elements, h_rim=0.6, max_shift=9)
    with pytest.raises(MeshError, match="elements"):
        station_of_elements(G, len(t.elements) - 1)
    st = station_of_elements(G, len(t.elements))
    assert st.min() == 0 and st.max() == 19 and np.bincount(st).tolist() == [32] * 20

"""Horn-tip columns fitted to the target's thickness (kneeprep.geometry.meniscus_tip)."""
import types

import numpy as np
import pytest

from hexgrid import block, hexes
from kneeprep.geometry.meniscus_tip import column_moves, fit_tip_columns, fit_tip_columns_of


def _wedge_target(y_bot_end=0.3, y_top=1.0, x_end=14.0):
    """Closed prism over x -2..x_end, z -1..3: top y = y_top, bottom rising linearly from
    y = 0 at x = 6 to ``y_bot_end`` at x = 12 (flat y = 0 for x < 6, on beyond 12)."""
    import trimesh
    xs = np.array([-2.0, 6.0, 12.0, x_end])

    def yb(x):
        return np.where(x <= 6.0, 0.0, y_bot_end * (x - 6.0) / 6.0)
    zs = np.array([-1.0, 3.0])
    V = []
    for x in xs:
        for z in zs:
            V.append([x, float(yb(x)), z]); V.append([x, y_top, z])
    V = np.array(V)  # index: 4 * ix + 2 * iz + (0 bottom, 1 top)
    F = []
    n = len(xs)

    def q(a, b, c, d):
        F.extend([[a, b, c], [a, c, d]])
    for ix in range(n - 1):
        a = 4 * ix; b = 4 * (ix + 1)
        q(a + 0, b + 0, b + 2, a + 2)          # bottom (z -1 -> 3)
        q(a + 1, a + 3, b + 3, b + 1)          # top
        q(a + 0, a + 1, b + 1, b + 0)          # side z = -1
        q(a + 2, b + 2, b + 3, a + 3)          # side z = 3
    q(0, 2, 3, 1)                              # end x = -2
    e = 4 * (n - 1)
    q(e + 0, e + 1, e + 3, e + 2)              # end x = x_end
    m = trimesh.Trimesh(V, np.array(F), process=True)
    trimesh.repair.fix_normals(m)
    assert m.is_watertight and m.volume > 0
    return types.SimpleNamespace(v=np.asarray(m.vertices), f=np.asarray(m.faces)), yb


def test_column_moves_on_a_rising_underside():
    """Block y 0..1 inside a prism whose underside rises toward the tip: each interior column
    of a station at x goes down to y_b(x) at the bottom, the top stays (y = 1 on both)."""
    X, G = block(nh=2, dy=0.5)
    tgt, yb = _wedge_target()
    mv = column_moves(X, G, [8, 10, 12], tgt)
    assert set(mv) == {(i, j) for i in (8, 10, 12) for j in (1, 2, 3)}
    for (i, j), (db, dt) in mv.items():
        assert np.allclose(db, [0.0, yb(float(i)), 0.0], atol=1e-9)
        assert np.allclose(dt, 0.0, atol=1e-9)
    # a column whose end is farther than max_mm from the target is left out
    assert column_moves(X, G, [12], tgt, max_mm=0.2) == {}
    # radial choice
    assert set(column_moves(X, G, [12], tgt, radial=[0, 4])) == {(12, 0), (12, 4)}


def test_fit_tip_columns_stretches_columns_evenly():
    X, G = block(nh=2, dy=0.5)
    el = hexes(G)
    tgt, yb = _wedge_target()
    Y, info = fit_tip_columns(X, G, "posterior", tgt, 4, el, guard=None)
    assert info["stations_moved"] == 4 and info["columns_moved"] == 12
    for i in range(13):
        for j in range(5):
            col = Y[G[:, j, i]]
            if i >= 9 and 1 <= j <= 3:  # fitted: bottom on the underside, nodes evenly between
                assert col[0, 1] == pytest.approx(yb(float(i)))
                assert col[-1, 1] == pytest.approx(1.0)
                assert np.allclose(np.diff(col[:, 1]), (1.0 - yb(float(i))) / 2)
                assert np.allclose(col[:, [0, 2]], X[G[:, j, i]][:, [0, 2]])
            else:
                assert np.array_equal(col, X[G[:, j, i]])
    # which="top": the tops are on the target already, nothing moves
    Yt, it = fit_tip_columns(X, G, "posterior", tgt, 4, el, guard=None, which="top")
    assert np.allclose(Yt, X)
    # the same block numbered from the other end (stations and radial columns reversed:
    # station 0 is now the tip): its anterior end gets the same fit
    Ga = G[:, ::-1, ::-1]
    Ya, ia = fit_tip_columns(X, Ga, "anterior", tgt, 4, hexes(Ga), guard=None)
    assert ia["columns_moved"] == 12 and np.allclose(Ya, Y)


def test_fit_tip_columns_guard_and_floor():
    """A move that squashes an element below the guard is undone, then tried at half and a
    quarter; a floor lets it through down to that value; nothing ever inverts."""
    X, G = block(nh=2, dy=0.5)
    el = hexes(G)
    tgt, yb = _wedge_target(y_bot_end=0.9)  # the underside rises 0.9 mm by x = 12
    from kneeprep.geometry.morph import _scaled_jacobian
    s0 = _scaled_jacobian(X, el)
    assert s0.min() == pytest.approx(1.0)
    Yg, ig = fit_tip_columns(X, G, "posterior", tgt, 6, el, guard=0.5)
    sg = _scaled_jacobian(Yg, el)
    assert sg.min() >= 0.5 - 1e-9
    Yf, iff = fit_tip_columns(X, G, "posterior", tgt, 6, el, guard=0.95, floor=0.5)
    assert _scaled_jacobian(Yf, el).min() >= 0.5 - 1e-9
    Yn, inn = fit_tip_columns(X, G, "posterior", tgt, 6, el, guard=1.0)
    assert inn["stations_moved"] == 0 and np.array_equal(Yn, X)
    assert inn["stations_guarded"] > 0


def test_fit_tip_columns_of_ends_and_bad_input():
    X, G = block(nh=2, dy=0.5)
    el = hexes(G)
    tgt, _ = _wedge_target()
    hi = dict(ends_moved=["posterior"], posterior=dict(cap_mode="keep"),
              anterior=dict(cap_mode="keep"))
    Y, moved = fit_tip_columns_of(X, G, hi, tgt, el, 4)
    assert moved and "tip_columns" in hi["posterior"] and "tip_columns" not in hi["anterior"]
    hc = dict(ends_moved=["posterior"], posterior=dict(cap_mode="axis"))
    Yc, mc = fit_tip_columns_of(X, G, hc, tgt, el, 4)
    assert not mc and np.array_equal(Yc, X)
    Yc2, mc2 = fit_tip_columns_of(X, G, hc, tgt, el, 4, cut_ends=True)
    assert mc2
    # an end the horn step left alone: only with TIP_UNMOVED_ENDS, over its own station count
    import kneeprep.geometry.meniscus_tip as MT
    hu = dict(ends_moved=[], posterior=dict(cap_mode="keep", kept=False))
    Yu, mu = fit_tip_columns_of(X, G, hu, tgt, el, 4)
    assert not mu and np.array_equal(Yu, X)
    old = MT.TIP_UNMOVED_ENDS, MT.TIP_UNMOVED_STATIONS
    try:
        MT.TIP_UNMOVED_ENDS, MT.TIP_UNMOVED_STATIONS = True, 2
        Yu, mu = fit_tip_columns_of(X, G, hu, tgt, el, 4)
        assert mu and hu["posterior"]["tip_columns"]["stations_moved"] == 2
        assert np.array_equal(Yu[G[:, :, :11].ravel()], X[G[:, :, :11].ravel()])
    finally:
        MT.TIP_UNMOVED_ENDS, MT.TIP_UNMOVED_STATIONS = old
    with pytest.raises(ValueError):
        fit_tip_columns(X, G, "middle", tgt, 4, el)
    with pytest.raises(ValueError):
        fit_tip_columns(X, G, "posterior", tgt, 0, el)
    with pytest.raises(ValueError):
        fit_tip_columns(X, G, "posterior", tgt, 4, el, which="sides")


def test_closest_forward_takes_the_foot_point_where_normals_agree():
    """Nodes near a flat square target (z = 0, normal +z, 1 mm triangles): a node whose normal
    agrees with the target's gets its foot point exactly (not the nearest vertex), also one
    below the plane; a node whose normal is opposite keeps its vertex correspondence."""
    from kneeprep.geometry.meniscus_tip import closest_forward
    from kneeprep.geometry.morph import Surface
    n = 5
    xs = np.arange(n + 1, dtype=float)
    V = np.array([[x, y, 0.0] for y in xs for x in xs])
    F = []
    for b in range(n):
        for a in range(n):
            p = b * (n + 1) + a
            F += [[p, p + 1, p + n + 2], [p, p + n + 2, p + n + 1]]
    tgt = Surface(V, np.array(F))
    Y = np.array([[1.3, 2.4, 0.7], [3.6, 1.2, -0.4], [2.2, 2.2, 0.3]])
    Yn = np.array([[0, 0, 1.0], [0, 0, 1.0], [0, 0, -1.0]])
    fwd0 = np.full((3, 3), 9.0); ok0 = np.array([False, True, False])
    fwd, ok = closest_forward(tgt, Y, Yn, fwd0, ok0)
    assert np.allclose(fwd[0], [0, 0, -0.7]) and np.allclose(fwd[1], [0, 0, 0.4])
    assert np.allclose(fwd[2], 9.0)  # normal against the target's: unchanged
    assert ok.tolist() == [True, True, False]


def test_column_moves_from_ends_when_the_middle_is_outside():
    """``from_ends``: on the rising underside the same moves as from the mid node; a station
    lowered 0.8 mm (its middle below the target) is skipped from the mid node, and from its
    ends goes up onto the underside (bottom) and the top face (top)."""
    X, G = block(nh=2, dy=0.5)
    tgt, yb = _wedge_target()
    a = column_moves(X, G, [8, 10, 12], tgt)
    b = column_moves(X, G, [8, 10, 12], tgt, from_ends=True)
    assert set(a) == set(b)
    for key in a:
        assert np.allclose(a[key][0], b[key][0], atol=1e-9)
        assert np.allclose(a[key][1], b[key][1], atol=1e-9)
    Xl = X.copy(); Xl[G[:, :, 12].ravel(), 1] -= 0.8
    assert column_moves(Xl, G, [12], tgt, max_mm=2.0) == {}
    c = column_moves(Xl, G, [12], tgt, max_mm=2.0, from_ends=True)
    assert set(c) == {(12, 1), (12, 2), (12, 3)}
    for db, dt in c.values():
        assert np.allclose(db, [0.0, 0.3 + 0.8, 0.0]) and np.allclose(dt, [0.0, 0.8, 0.0])

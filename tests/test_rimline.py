"""Rim curves of closed plate targets (kneeprep.geometry.rimline): analytic cases."""
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from test_morph import _boundary_surface  # noqa: E402

from kneeprep.geometry.rimline import (RimLoop, _euler_circuits, cut_necks, place_on_loop,
                                       rim_loop_points, rim_miss, smooth_closed)


def circle(R, n, z=0.0, phase=0.0):
    a = phase + 2 * np.pi * np.arange(n) / n
    return np.stack([R * np.cos(a), R * np.sin(a), np.full(n, z)], axis=1)


def length(p):
    return np.linalg.norm(np.roll(p, -1, axis=0) - p, axis=1).sum()


def test_euler_circuit_square_and_figure_eight():
    sq = np.array([[0, 1], [1, 2], [2, 3], [3, 0]])
    w = _euler_circuits(sq)
    assert len(w) == 1 and sorted(w[0].tolist()) == [0, 1, 2, 3]
    # two triangles sharing vertex 0 (a pinch): one closed walk through all 6 edges
    eight = np.array([[0, 1], [1, 2], [2, 0], [0, 3], [3, 4], [4, 0]])
    w = _euler_circuits(eight)
    assert len(w) == 1 and len(w[0]) == 6
    steps = {tuple(sorted((int(a), int(b)))) for a, b in zip(w[0], np.roll(w[0], -1))}
    assert steps == {tuple(sorted(e)) for e in eight.tolist()}
    # two separate loops -> two walks
    two = np.r_[sq, sq + 10]
    assert sorted(len(x) for x in _euler_circuits(two)) == [4, 4]


def crack_circle(R=10.0, depth=5.0, width=0.3, ds=0.05):
    """A circle with a straight crack cut in from the rim at angle 0 (two walls ``width`` apart,
    ``depth`` deep), densely sampled."""
    n = int(2 * np.pi * R / ds)
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    half = np.arcsin(width / 2 / R)
    keep = (a > half) & (a < 2 * np.pi - half)
    arc = np.stack([R * np.cos(a[keep]), R * np.sin(a[keep]), 0 * a[keep]], 1)
    x = np.arange(R * np.cos(half), R - depth, -ds)
    # the arc runs from +half round to -half (ends at y < 0); then in along y = -w/2 to the
    # crack's tip and back out along y = +w/2 to the arc's start
    inward = np.stack([x, np.full(len(x), -width / 2), 0 * x], 1)
    outward = np.stack([x[::-1], np.full(len(x), width / 2), 0 * x], 1)
    return np.vstack([arc, inward, outward])


def test_cut_necks_removes_crack_keeps_circle():
    R, depth = 10.0, 5.0
    pts = crack_circle(R, depth)
    L0 = length(pts)
    assert L0 == pytest.approx(2 * np.pi * R + 2 * depth, rel=0.01)
    out, cuts = cut_necks(pts, neck=1.0)
    assert len(cuts) == 1
    # the crack's two walls, plus the bit of circle across its mouth where the walls' ends are
    # still within ``neck`` of each other (mouth 0.3 mm, neck 1 mm)
    assert 2 * depth < cuts[0] < 2 * depth + 1.0
    assert length(out) == pytest.approx(2 * np.pi * R, rel=0.01)
    r = np.linalg.norm(out[:, :2], axis=1)
    assert r.min() > R - 0.5          # nothing of the crack is left
    # a plain circle has no neck
    c = circle(R, 1200)
    out2, cuts2 = cut_necks(c, neck=1.0)
    assert cuts2 == [] and len(out2) == len(c)


def test_smooth_closed_circle_shrinks_by_gaussian_factor():
    # convolving x(s) = R cos(s / R) with a Gaussian of width sigma (in s) gives
    # R exp(-sigma^2 / (2 R^2)) cos(s / R)
    R, sigma = 5.0, 1.0
    c = circle(R, 3000)
    out = smooth_closed(c, sigma)
    r = np.linalg.norm(out[:, :2], axis=1)
    assert r.mean() == pytest.approx(R * np.exp(-sigma ** 2 / (2 * R ** 2)), rel=2e-4)
    assert r.std() < 1e-9


def test_rimloop_point_and_closest():
    R = 4.0
    loop = RimLoop(circle(R, 4000))
    assert loop.length == pytest.approx(2 * np.pi * R, rel=1e-5)
    p = loop.point(np.array([0.0, 0.25, 0.5, 1.75]))
    np.testing.assert_allclose(p[:, :2], [[R, 0], [0, R], [-R, 0], [0, -R]], atol=1e-5)
    q, d, _ = loop.closest(np.array([[2 * R, 0, 1.0]]))
    np.testing.assert_allclose(q[0], [R, 0, 0], atol=1e-5)
    assert d[0] == pytest.approx(np.hypot(R, 1.0), rel=1e-6)


@pytest.mark.parametrize("reverse", [False, True])
def test_place_on_loop_keeps_order_and_evens_spacing(reverse):
    R, k = 10.0, 16
    loop = RimLoop(circle(R, 4000))
    # rim nodes bunched into half the circle (as after a rim cut across a lobe), in order
    a = np.pi * np.arange(k) / k
    rim = np.stack([R * np.cos(a), R * np.sin(a), 0 * a], 1)
    if reverse:
        rim = rim[::-1]
    p0, t0, info0 = place_on_loop(rim, loop, n_even=0)
    np.testing.assert_allclose(p0, rim, atol=1e-3)   # the correspondence alone keeps them
    p, t, info = place_on_loop(rim, loop, n_even=2000)
    ang = np.unwrap(np.arctan2(p[:, 1], p[:, 0]))
    steps = np.diff(np.r_[ang, ang[0] + (-2 * np.pi if reverse else 2 * np.pi)])
    assert np.all(np.sign(steps) == (-1 if reverse else 1))        # cyclic order kept
    np.testing.assert_allclose(np.abs(steps), 2 * np.pi / k, rtol=1e-3)  # evenly spaced
    assert info["spacing_mm"][2] == pytest.approx(2 * np.pi * R / k, rel=1e-3)


def test_rim_loop_points_square_with_pinched_hole():
    # a 10 mm square loop (vertices every 1 mm) with a 2 x 2 mm loop hanging on one vertex
    sq = [(x, 0) for x in range(10)] + [(10, y) for y in range(10)] + \
         [(10 - x, 10) for x in range(10)] + [(0, 10 - y) for y in range(10)]
    v = [(x, y, 0.0) for x, y in sq]
    n = len(v)
    e = [(i, (i + 1) % n) for i in range(n)]
    j = sq.index((5, 0))  # hole: (5,0) -> (5.5,1) -> (5,2) -> (4.5,1) -> (5,0), inside
    v += [(5.5, 1, 0), (5, 2, 0), (4.5, 1, 0)]
    e += [(j, n), (n, n + 1), (n + 1, n + 2), (n + 2, j)]
    v = np.array(v, float)
    pts, info, walk = rim_loop_points(v, np.array(e), ds=0.05, neck=0.5, sigma=0.0)
    assert info["raw_length_mm"] == pytest.approx(40 + 2 * np.hypot(0.5, 1) * 2, rel=1e-9)
    assert len(info["cut_mm"]) == 1
    assert info["length_mm"] == pytest.approx(40.0, abs=0.15)


def test_rim_miss_straight_line():
    a = np.array([[0.0, 0, 0]]); b = np.array([[10.0, 0, 0]])
    nodes = np.array([[0.0, 0, 0], [10.0, 0, 0]])
    assert rim_miss(a, b, nodes, dist=2.0, ds=0.01) == pytest.approx(6.0, abs=0.02)
    assert rim_miss(a, b, np.array([[5.0, 0, 0]]), dist=6.0) == 0.0



def _template_plate():
    """The medial tibial template's own boundary as a closed target (mm, template frame),
    triangles outward (also used by tests/test_repair.py)."""
    from kneeprep.geometry.templates import load_template
    t = load_template("medial_tibial_cartilage")
    v, f = _boundary_surface(t)
    if np.einsum("ij,ij->i", v[f[:, 0]], np.cross(v[f[:, 1]], v[f[:, 2]])).sum() < 0:
        f = f[:, ::-1]
    return t, v, f


@pytest.mark.slow
def test_rim_follow_on_the_template_plate():
    """``rim_follow`` on a plate target that is the template's own shape: the rim curves are
    the rim (no neck cut; the clean curve as long as the raw rim within the smoothing's chord
    loss), every top rim node is an anchor of the correspondence, no rim line is left more
    than 2 mm from the rim nodes, nothing inverts, and the mesh boundary is within the issue's
    distance targets."""
    from kneeprep.geometry.mesh_params import MeshParams
    from kneeprep.geometry.morph import morph_template
    from kneeprep.model.model import TriSurface
    t, v, f = _template_plate()
    res = morph_template(t, TriSurface(v, f), None,
                         MeshParams(frame="opensim", rim_follow="always"))
    r = res.report
    rl = r["rim_line"]
    assert r["quality"]["n_inverted"] == 0
    assert list(rl["rim_follow"]["loops"]) == ["top"]  # the deep rim slides (rim_follow_deep)
    lp = rl["rim_follow"]["loops"]["top"]
    assert lp["cut_mm"] == []
    assert lp["length_mm"] == pytest.approx(lp["raw_length_mm"], rel=0.03)
    for face in ("top", "bottom"):
        assert rl[face]["missed_mm"] == 0.0
    top = rl["rim_follow"]["placement"][0]
    assert top["n_anchors"] == top["n_rim"] == 72
    dm = r["distance_mm"]["mesh_to_target"]
    assert dm["mean"] <= 0.1 and dm["max"] <= 0.5, dm

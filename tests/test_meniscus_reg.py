"""Noise-stable control points of the meniscus registration (kneeprep.geometry.meniscus_reg)."""
import numpy as np

from kneeprep.geometry.meniscus_reg import (StableControls, averaged, cube_subsample, diag_of,
                                            schedule)


def _grid(n=6, m=4, d=1.0):
    x, y = np.meshgrid(np.arange(n) * d, np.arange(m) * d, indexing="ij")
    return np.c_[x.ravel(), y.ravel(), np.zeros(x.size)]


def _edges(n=6, m=4):
    G = np.arange(n * m).reshape(n, m)
    return np.r_[np.c_[G[:-1].ravel(), G[1:].ravel()], np.c_[G[:, :-1].ravel(), G[:, 1:].ravel()]]


def test_cube_subsample_one_per_cube():
    # 6 x 4 unit grid (shifted half a cell so no point lies on a cube face), cubes of side 2:
    # 3 x 2 cubes, each holding 4 points; the first of each is returned
    P = _grid() + 0.25
    ci = cube_subsample(P, 2.0)
    assert len(ci) == 6
    key = np.floor((P[ci] - P.min(0)) / 2.0)
    assert len(np.unique(key, axis=0)) == 6
    # every returned point is the lowest index of its cube
    allkey = np.floor((P - P.min(0)) / 2.0)
    for c in ci:
        same = np.flatnonzero((allkey == allkey[c]).all(1))
        assert c == same.min()


def test_schedule_is_the_registration_formula():
    sig, side = schedule(diag=40.0, h=1.0, n_it=10, sigma_start=0.25, sigma_end=2.5)
    assert np.isclose(sig[0], 10.0) and np.isclose(sig[-1], 2.5)
    r = sig[1:] / sig[:-1]
    assert np.allclose(r, r[0])                    # geometric
    assert np.allclose(side, np.maximum(sig / 2.5, 1.0))
    assert np.isclose(side[-1], 1.0)


def test_subsets_are_the_same_nodes_under_perturbation_and_scale():
    ref = _grid(12, 8)
    E = _edges(12, 8)
    bnd = np.arange(len(ref))
    a = StableControls(ref, bnd, E, 5, 0.25, 2.5, subsets=True, average=0.0)
    b = StableControls(2.0 * ref, bnd, E, 5, 0.25, 2.5, subsets=True, average=0.0)
    for s1, s2 in zip(a.sets, b.sets):                 # the rule is scale-free
        assert np.array_equal(s1, s2)
    # the grid points sit on the cube faces: a 1e-6 shift of the current positions moves
    # the plain per-iteration subset, not the stable one
    rng = np.random.default_rng(0)
    Y = ref + rng.normal(0, 1e-6, ref.shape)
    Yn = np.tile([0.0, 0.0, 1.0], (len(ref), 1))
    disp = np.zeros_like(ref); use = np.ones(len(ref), bool)
    side = a.side_ref[-1]
    c0, _ = a.controls(4, ref, Yn, disp, use, side)
    c1, _ = a.controls(4, Y, Yn, disp, use, side)
    assert np.allclose(c0[:, :2], ref[a.sets[4], :2]) and np.allclose(c1, Y[a.sets[4]])
    plain0 = cube_subsample(ref, side); plain1 = cube_subsample(Y, side)
    assert not np.array_equal(plain0, plain1)
    # a control node without a displacement is left out
    use[a.sets[4][0]] = False
    c2, _ = a.controls(4, ref, Yn, disp, use, side)
    assert len(c2) == len(a.sets[4]) - 1


def test_average_of_linear_field_at_symmetric_node_is_its_value():
    P = _grid(9, 9)
    Yn = np.tile([0.0, 0.0, 1.0], (len(P), 1))
    A = np.array([[0.1, -0.2, 0.0], [0.3, 0.05, 0.0], [0.0, 0.1, 0.0]])
    disp = P @ A.T + np.array([0.5, -1.0, 0.2])
    use = np.ones(len(P), bool)
    c = 4 * 9 + 4                                       # the centre node (4, 4)
    got = averaged(P, Yn, disp, use, np.array([c]), 1.0)
    assert np.allclose(got[0], disp[c])
    # a constant field is returned exactly anywhere (corner too)
    got = averaged(P, Yn, np.tile([1.0, 2.0, 3.0], (len(P), 1)), use, np.array([0, c]), 1.5)
    assert np.allclose(got, [1.0, 2.0, 3.0])
    # one outlier among the neighbours moves the average by its weight share only
    d2 = np.zeros_like(P); d2[c + 1] = [1.0, 0.0, 0.0]
    got = averaged(P, Yn, d2, use, np.array([c]), 1.0)
    w = np.exp(-((P - P[c]) ** 2).sum(1) / 2.0); w[((P - P[c]) ** 2).sum(1) > 4.0] = 0
    assert np.isclose(got[0, 0], w[c + 1] / w.sum())


def test_average_keeps_the_two_faces_apart():
    # two parallel sheets 0.5 apart with opposite normals, displacements +1 / -1 along z:
    # averaging over a width wider than the gap keeps each face's own displacement
    top = _grid(5, 5) + [0, 0, 0.5]; bot = _grid(5, 5)
    Y = np.r_[top, bot]
    Yn = np.r_[np.tile([0, 0, 1.0], (25, 1)), np.tile([0, 0, -1.0], (25, 1))]
    disp = np.r_[np.tile([0, 0, 1.0], (25, 1)), np.tile([0, 0, -1.0], (25, 1))]
    got = averaged(Y, Yn, disp, np.ones(50, bool), np.array([12, 37]), 1.0)
    assert np.allclose(got, [[0, 0, 1.0], [0, 0, -1.0]])
    # without the normal test the two would mix
    mixed = averaged(Y, Yn, disp, np.ones(50, bool), np.array([12]), 1.0, cos_min=-2.0)
    assert mixed[0, 2] < 0.5


def test_diag_of():
    assert np.isclose(diag_of(np.array([[0, 0, 0], [3, 4, 12.0]])), 13.0)


def test_current_frame_subsets_are_the_registration_rule():
    # subsets=False, average 0: the controls are morph._subsample's (on the used nodes)
    from kneeprep.geometry.morph import _subsample
    rng = np.random.default_rng(3)
    ref = _grid(12, 8); E = _edges(12, 8)
    Y = ref + rng.normal(0, 0.2, ref.shape)
    Yn = np.tile([0.0, 0.0, 1.0], (len(ref), 1))
    disp = rng.normal(0, 1, ref.shape); use = rng.random(len(ref)) > 0.2
    a = StableControls(ref, np.arange(len(ref)), E, 5, 0.25, 2.5, subsets=False, average=0.0)
    c, d = a.controls(2, Y, Yn, disp, use, 1.7)
    ci = _subsample(Y[use], 1.7)
    assert np.allclose(c, Y[use][ci]) and np.allclose(d, disp[use][ci])

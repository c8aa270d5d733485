"""kneeprep.geometry.global_opt: the energy, its gradient and the optimiser on meshes whose best
node positions are known."""
import numpy as np
import pytest

from kneeprep.geometry import global_opt as G
from kneeprep.geometry.quality import hex_quality

CUBE = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0],
                 [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]], float)


def grid(nx, ny, nz, h=(1.0, 1.0, 1.0)):
    """A structured block of nx x ny x nz hex8 elements (C3D8 order)."""
    idx = np.arange((nx + 1) * (ny + 1) * (nz + 1)).reshape(nz + 1, ny + 1, nx + 1)
    z, y, x = np.meshgrid(np.arange(nz + 1), np.arange(ny + 1), np.arange(nx + 1), indexing="ij")
    X = np.stack([x.ravel() * h[0], y.ravel() * h[1], z.ravel() * h[2]], axis=1).astype(float)
    el = []
    for k in range(nz):
        for j in range(ny):
            for i in range(nx):
                b = [idx[k, j, i], idx[k, j, i + 1], idx[k, j + 1, i + 1], idx[k, j + 1, i]]
                t = [idx[k + 1, j, i], idx[k + 1, j, i + 1], idx[k + 1, j + 1, i + 1],
                     idx[k + 1, j + 1, i]]
                el.append(b + t)
    return X, np.array(el, np.int64)


class _Proj:
    """A projector with given groups; every other node of the mesh free unless fixed."""

    def __init__(self, n, groups, fixed=()):
        self.groups = groups
        self.fixed = np.zeros(n, bool)
        for idx, _ in groups.values():
            self.fixed[idx] = True
        self.fixed[list(fixed)] = True
        self.coupled = None
        self.post = None


def test_energy_of_boxes_is_the_corner_count():
    # q = 1 at every corner of a rectangular box, and no edge ratio above the knee
    for h in [(1, 1, 1), (2.0, 0.5, 0.3)]:
        E, _ = G.energy(CUBE * h, np.arange(8)[None], p=4.0, w_ar=1.0, ar_knee=8.0)
        assert E == pytest.approx(8.0, rel=1e-12)


def test_aspect_term_above_the_knee():
    # a 1 x 1 x 0.05 box: 8 edges of 1 mm over 4 of 0.05 mm, ratio 20: 32 ordered pairs above
    # the knee 8, each (20 - 8)^2
    E, _ = G.energy(CUBE * (1, 1, 0.05), np.arange(8)[None], p=4.0, w_ar=0.5, ar_knee=8.0)
    assert E == pytest.approx(8.0 + 0.5 * 32 * 12.0 ** 2, rel=1e-10)
    E0, _ = G.energy(CUBE * (1, 1, 0.2), np.arange(8)[None], p=4.0, w_ar=0.5, ar_knee=8.0)
    assert E0 == pytest.approx(8.0, rel=1e-12)  # ratio 5, below the knee


@pytest.mark.parametrize("p,w_ar,knee,delta", [(4.0, 1.0, 3.0, 0.0), (2.0, 0.0, 8.0, 0.01),
                                               (6.0, 2.0, 1.5, 0.001)])
def test_gradient_matches_finite_differences(p, w_ar, knee, delta):
    rng = np.random.default_rng(3)
    X, el = grid(2, 1, 1, (1.0, 0.8, 0.3))
    X = X + rng.normal(0, 0.06, X.shape)
    E, Gr = G.energy(X, el, p, w_ar, knee, delta)
    num = np.zeros_like(X)
    h = 1e-6
    for i in range(len(X)):
        for d in range(3):
            Xp = X.copy(); Xp[i, d] += h
            Xm = X.copy(); Xm[i, d] -= h
            num[i, d] = (G.energy(Xp, el, p, w_ar, knee, delta)[0]
                         - G.energy(Xm, el, p, w_ar, knee, delta)[0]) / (2 * h)
    assert np.abs(num - Gr).max() <= 1e-5 * np.abs(Gr).max()


def test_regularised_determinant_leads_out_of_inversion():
    # an inverted corner (node 6 pushed through the opposite corner) has finite energy with
    # delta > 0, and the gradient at that node points back towards its place
    X = CUBE.copy(); X[6] = [-0.2, -0.2, -0.2]
    E, Gr = G.energy(X, np.arange(8)[None], 2.0, 0.0, 8.0, 0.05)
    assert np.isfinite(E)
    assert np.dot(-Gr[6], CUBE[6] - X[6]) > 0


def test_free_centre_node_goes_back_to_the_centre():
    X, el = grid(2, 2, 2)
    c = 13  # the only interior node of the 3 x 3 x 3 node grid
    assert np.allclose(X[c], [1, 1, 1])
    Xd = X.copy(); Xd[c] += [0.3, -0.2, 0.25]
    outer = np.setdiff1d(np.arange(len(X)), [c])
    Y, info = G.optimize(Xd, el, _Proj(len(X), {}, fixed=outer), rounds=2)
    assert np.abs(Y[c] - [1, 1, 1]).max() < 1e-4
    assert hex_quality(Y, el)["scaled_jacobian"].min() > 0.9999
    assert np.array_equal(Y[outer], Xd[outer])


def test_untangles_an_inverted_block():
    X, el = grid(2, 2, 2)
    c = 13
    Xd = X.copy(); Xd[c] = [1.8, 1.7, 1.6]  # beyond the far corner of its elements
    assert (hex_quality(Xd, el)["jacobian"] <= 0).any()
    outer = np.setdiff1d(np.arange(len(X)), [c])
    Y, info = G.optimize(Xd, el, _Proj(len(X), {}, fixed=outer), rounds=3)
    assert (hex_quality(Y, el)["jacobian"] > 0).all()
    assert info["key_before"][0] > 0 and info["key_after"][0] == 0


def test_boundary_node_slides_on_its_plane_to_the_symmetric_place():
    # 2 x 2 x 1 block: the middle node of the bottom face moves in the plane z = 0 (its
    # projector), every other node is fixed; the best place is the middle again
    X, el = grid(2, 2, 1)
    b = 4
    assert np.allclose(X[b], [1, 1, 0])

    def onto_plane(p):
        q = np.array(p, float); d = np.abs(q[:, 2]); q[:, 2] = 0.0
        return q, d, np.zeros(len(q), int)
    Xd = X.copy(); Xd[b] = [1.35, 0.8, 0.0]
    others = np.setdiff1d(np.arange(len(X)), [b])
    Y, info = G.optimize(Xd, el, _Proj(len(X), {"bottom": (np.array([b]), onto_plane)},
                                       fixed=others), rounds=3)
    assert abs(Y[b, 2]) < 1e-12
    assert np.abs(Y[b, :2] - [1, 1]).max() < 1e-3


def test_never_worse_than_the_input():
    # a perfect block is already optimal: the result is the input, unchanged
    X, el = grid(3, 2, 2, (1.0, 1.2, 0.4))
    Y, info = G.optimize(X, el, _Proj(len(X), {}), rounds=2)
    assert info["key_after"] <= info["key_before"]
    assert hex_quality(Y, el)["scaled_jacobian"].min() == pytest.approx(1.0, abs=1e-9)


def test_coupled_inner_nodes_follow_their_column_ends():
    # a column of 3 elements whose two inner node layers are set between its ends: the
    # optimisation keeps them on the straight line at 1/3 and 2/3
    X, el = grid(1, 1, 3, (1.0, 1.0, 0.3))
    cols = np.array([[i, i + 4, i + 8, i + 12] for i in range(4)])
    p = _Proj(len(X), {})
    p.coupled = cols
    p.fixed[cols[:, 0]] = True  # bottom fixed, top free
    Xd = X.copy(); Xd[cols[:, -1]] += [[0.2, 0.1, 0.0], [0.0, 0.0, 0.0], [-0.1, 0.1, 0.0],
                                       [0.0, -0.2, 0.0]]
    Xd[cols[:, 1:-1]] = Xd[cols[:, :1]] + np.array([1 / 3, 2 / 3])[None, :, None] * (
        Xd[cols[:, -1:]] - Xd[cols[:, :1]])
    Y, info = G.optimize(Xd, el, p, rounds=2)
    fr = np.array([1 / 3, 2 / 3])[None, :, None]
    assert np.allclose(Y[cols[:, 1:-1]], Y[cols[:, :1]] + fr * (Y[cols[:, -1:]] - Y[cols[:, :1]]))
    assert hex_quality(Y, el)["scaled_jacobian"].min() > hex_quality(Xd, el)["scaled_jacobian"].min()


def test_face_distance_and_the_distance_gate_of_the_key():
    # the bottom faces of a 2 x 2 x 1 block measured against the plane z = 0 (two triangles):
    # 0 mm; the middle bottom node lifted by 0.3 mm: its corner samples are 0.3 mm off, and the
    # key ranks that mesh behind the flat one once the gate is below 0.3 mm
    from kneeprep.geometry.morph import Surface
    X, el = grid(2, 2, 1)
    plane = Surface(np.array([[-5, -5, 0], [5, -5, 0], [5, 5, 0], [-5, 5, 0]], float),
                    np.array([[0, 1, 2], [0, 2, 3]]))
    bottom = el[:, [0, 3, 2, 1]]
    faces = [(bottom, plane)]
    assert G.max_face_distance(X, faces) == pytest.approx(0.0, abs=1e-12)
    Xl = X.copy(); Xl[4, 2] = 0.3
    assert G.max_face_distance(Xl, faces) == pytest.approx(0.3, abs=1e-12)
    k_flat = G.result_key(X, el, distance=G.max_face_distance(X, faces), dist_cap=0.2)
    k_up = G.result_key(Xl, el, distance=G.max_face_distance(Xl, faces), dist_cap=0.2)
    assert k_flat[1] == 0 and k_up[1] == 1 and k_flat < k_up
    assert G.result_key(Xl, el, distance=G.max_face_distance(Xl, faces), dist_cap=0.5)[1] == 0


def test_better_takes_no_trade_between_the_element_figures():
    # key: (inverted, far, unmet, -min SJ, AR excess, -p1)
    base = (0, 0, 3, -0.010, 49.7, -0.055)
    assert G.better((0, 0, 2, -0.005, 400.0, -0.01), base)       # fewer targets unmet
    assert not G.better((0, 0, 3, -0.016, 414.7, -0.094), base)  # SJ up, AR far worse
    assert G.better((0, 0, 3, -0.016, 40.0, -0.094), base)       # all three better
    assert G.better((0, 0, 3, -0.010, 49.7, -0.060), base)       # one better, none worse
    assert not G.better(base, base)
    assert not G.better((1, 0, 0, -0.9, 0.0, -0.9), base)        # more inverted
    assert not G.better((0, 1, 0, -0.9, 0.0, -0.9), base)        # beyond the distance gate


def test_volume_gate_of_the_key():
    # a unit cube against a target of 1.015 mm^3 (error -1.5 %): within a 2 % gate; against
    # 1.05 mm^3 (-4.8 %) beyond it, ranked behind the same mesh without the gate
    el = np.arange(8)[None]
    assert G.result_key(CUBE, el, volume=(1.015, 0.02))[1] == 0
    k = G.result_key(CUBE, el, volume=(1.05, 0.02))
    assert k[1] == 1 and G.better(G.result_key(CUBE, el), k)


def _lifted_block():
    """A 2 x 2 x 1 block whose bottom middle node sits 0.3 mm above its plane z = 0 and off
    the middle (the offset an earlier face fit could have left), every other node fixed; the
    bottom faces measured against the plane."""
    from kneeprep.geometry.morph import Surface
    X, el = grid(2, 2, 1)
    b = 4
    plane = Surface(np.array([[-5, -5, 0], [5, -5, 0], [5, 5, 0], [-5, 5, 0]], float),
                    np.array([[0, 1, 2], [0, 2, 3]]))

    def onto_plane(p):
        q = np.array(p, float); d = np.abs(q[:, 2]); q[:, 2] = 0.0
        return q, d, np.zeros(len(q), int)
    Xd = X.copy(); Xd[b] = [1.35, 0.8, 0.3]
    others = np.setdiff1d(np.arange(len(X)), [b])
    proj = _Proj(len(X), {"bottom": (np.array([b]), onto_plane)}, fixed=others)
    return Xd, el, proj, [(el[:, [0, 3, 2, 1]], plane)], b


def test_polish_takes_the_round_back_onto_the_target():
    # the rounds keep the node's 0.3 mm offset (distance 0.3 mm); a polish that puts the node
    # back onto its plane gives the perfect block (SJ 1, distance 0), which the rank prefers
    Xd, el, proj, faces, b = _lifted_block()

    def onto(Y):
        Y = Y.copy(); Y[b, 2] = 0.0
        return Y
    Y0, i0 = G.optimize(Xd, el, proj, rounds=2, faces=faces, dist_max=0.5)
    assert abs(Y0[b, 2] - 0.3) < 1e-9 and G.max_face_distance(Y0, faces) == pytest.approx(0.3)
    Y, info = G.optimize(Xd, el, proj, rounds=2, faces=faces, dist_max=0.5, polish=onto)
    assert info["rounds"][0].get("polished") is True
    assert info["rounds"][0]["max_distance_polished_mm"] == pytest.approx(0.0, abs=1e-12)
    assert np.abs(Y[b] - [1, 1, 0]).max() < 1e-3
    assert hex_quality(Y, el)["scaled_jacobian"].min() == pytest.approx(1.0, abs=1e-5)


def test_a_worse_polish_is_not_taken():
    # a polish that lifts the node further (0.6 mm, past the 0.5 mm gate) is ranked behind the
    # round it came from: the result is the unpolished optimisation's
    Xd, el, proj, faces, b = _lifted_block()

    def lift(Y):
        Y = Y.copy(); Y[b, 2] = 0.6
        return Y
    Y0, _ = G.optimize(Xd, el, proj, rounds=2, faces=faces, dist_max=0.5, far_gate=1.0)
    Y, info = G.optimize(Xd, el, proj, rounds=2, faces=faces, dist_max=0.5, far_gate=1.0,
                         polish=lift)
    assert not any(r.get("polished") for r in info["rounds"])
    assert info["rounds"][0]["key_polished"][1] == 1  # beyond the gate
    assert np.array_equal(Y, Y0)


def test_distance_as_a_target_and_the_stop_once_met():
    # the final pass's rank with the distance as a target: the lifted block with its node over
    # the middle (every element target met, distance 0.3 mm against a 0.1 mm limit) counts 1
    # target unmet; the polish puts the node back on its plane, every target is then met and
    # the pass stops after the first round
    Xd, el, proj, faces, b = _lifted_block()
    Xd[b] = [1.0, 1.0, 0.3]
    assert G.result_key(Xd, el)[2] == 0

    def onto(Y):
        Y = Y.copy(); Y[b, 2] = 0.0
        return Y
    Y, info = G.optimize(Xd, el, proj, rounds=3, faces=faces, dist_max=0.1, far_gate=10.0,
                         only_if_unmet=True, polish=onto, distance_as_target=True)
    assert info["key_before"][2] == 1 and info["key_before"][-1] == pytest.approx(0.2)
    assert len(info["rounds"]) == 1 and info["stopped"] == "every target met"
    assert info["key_after"][2] == 0 and info["key_after"][-1] == 0.0
    # without the distance as a target the input meets every target the rank counts: skipped
    _, info0 = G.optimize(Xd, el, proj, rounds=3, faces=faces, dist_max=0.1, far_gate=10.0,
                          only_if_unmet=True, polish=onto)
    assert "skipped" in info0 and info0["rounds"] == []

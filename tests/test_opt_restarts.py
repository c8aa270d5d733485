"""Jittered restarts of the local quality optimisation (kneeprep.geometry.opt_restarts, S9-H3)."""
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).parent))
from hexgrid import block, hexes  # noqa: E402

from kneeprep.geometry import morph, opt_restarts  # noqa: E402
from kneeprep.geometry.untangle import corner_sj_min  # noqa: E402


def _cube_grid(n):
    """n x n x n elements of unit size: nodes, elements, a topology stand-in (adj, edges) and a
    projector whose only group pins the outer nodes (projection onto the nearest outer node)."""
    X, G = block(nc=n, nr=n, nh=n, dx=1.0, dz=1.0, dy=1.0)
    el = hexes(G)
    e = np.unique(np.sort(el[:, morph.HEX_EDGES].reshape(-1, 2), axis=1), axis=0)
    A = sp.coo_matrix((np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])),
                      shape=(len(X), len(X))).tocsr()
    A.data[:] = 1.0
    outer = np.flatnonzero(((X == 0) | (X == n)).any(1))
    tree = cKDTree(X[outer]); P = X[outer].copy()

    def pin(Q):
        return P[tree.query(Q)[1]], None
    proj = SimpleNamespace(groups={"outer": (outer, pin)})
    return X, el, SimpleNamespace(adj=A, edges=e), proj


def test_grid_is_positive():
    X, el, _, _ = _cube_grid(2)
    assert np.allclose(corner_sj_min(np.ascontiguousarray(X), np.ascontiguousarray(el, np.int64)), 1)


def test_centre_node_returns_to_the_centre():
    # 2 x 2 x 2 unit cubes with the outer nodes pinned: the centre node's optimum is the centre
    # (all eight elements unit cubes, scaled Jacobian 1), which its Laplacian trial reaches
    X, el, topo, proj = _cube_grid(2)
    c = np.flatnonzero((X == 1).all(1))[0]
    Xd = X.copy(); Xd[c] += (0.4, 0.3, 0.2)
    for k in (0, 3):
        Y = morph.optimize_quality(Xd, el, topo, proj, restarts=k)
        assert np.allclose(Y, X, atol=1e-12)
        sj = corner_sj_min(np.ascontiguousarray(Y), np.ascontiguousarray(el, np.int64))
        assert np.allclose(sj, 1.0)


def test_opt_key_order():
    t = 0.5
    sc = np.array([0.1, 0.1])  # the score ranks only after the scaled Jacobian
    k_inv = opt_restarts.opt_key(sc, np.array([-0.1, 0.9]), t)
    k_low = opt_restarts.opt_key(sc, np.array([0.1, 0.9]), t)
    k_p1 = opt_restarts.opt_key(sc, np.array([0.2, 0.4]), t)
    k_best = opt_restarts.opt_key(sc, np.array([0.2, 0.9]), t)
    k_sc = opt_restarts.opt_key(np.array([0.05, 0.9]), np.array([0.2, 0.9]), t)
    assert k_inv[0] == 1 and k_low[0] == 0 and k_low[1] == -0.1
    assert np.isclose(k_p1[2], -(0.2 + 0.01 * 0.2)) and k_best[4] == 2 and k_sc[4] == 1
    assert sorted([k_inv, k_sc, k_low, k_p1, k_best]) == [k_best, k_sc, k_p1, k_low, k_inv]


def test_jittered_is_seeded_and_keeps_group_nodes_on_their_part():
    X, el, topo, proj = _cube_grid(3)
    A = opt_restarts.jittered(X, proj, 1e-3, 5)
    B = opt_restarts.jittered(X, proj, 1e-3, 5)
    C = opt_restarts.jittered(X, proj, 1e-3, 6)
    assert np.array_equal(A, B) and not np.array_equal(A, C)
    outer = proj.groups["outer"][0]
    inner = np.setdiff1d(np.arange(len(X)), outer)
    assert np.array_equal(A[outer], X[outer])
    d = A[inner] - X[inner]
    assert 0 < np.abs(d).max() < 6e-3


def test_restart_is_never_worse_than_the_plain_run():
    X, el, topo, proj = _cube_grid(4)
    rng = np.random.default_rng(3)
    inner = np.setdiff1d(np.arange(len(X)), proj.groups["outer"][0])
    Xd = X.copy(); Xd[inner] += rng.uniform(-0.3, 0.3, (len(inner), 3))
    e64 = np.ascontiguousarray(el, np.int64)
    plain = morph.optimize_quality(Xd, el, topo, proj, target=0.95, n_iter=2)
    assert np.array_equal(plain, morph.optimize_quality(Xd, el, topo, proj, target=0.95,
                                                        n_iter=2, restarts=0))
    Y, info = opt_restarts.restarted(morph.optimize_quality, Xd, el, topo, proj, 4,
                                     target=0.95, n_iter=2)
    assert len(info["keys"]) == 5 and info["keys"][0] == opt_restarts.opt_key(
        morph._opt_score(np.ascontiguousarray(plain), e64),
        corner_sj_min(np.ascontiguousarray(plain), e64), 0.95)
    assert info["keys"][info["kept"]] == min(info["keys"])
    assert info["keys"][info["kept"]] <= info["keys"][0]
    Y2, _ = opt_restarts.restarted(morph.optimize_quality, Xd, el, topo, proj, 4,
                                   target=0.95, n_iter=2)
    assert np.array_equal(Y, Y2)  # deterministic

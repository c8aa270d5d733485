"""Tests of kneeprep.geometry.untangle on small structured blocks with known tangles."""
import numpy as np

from kneeprep.geometry.quality import hex_quality
from kneeprep.geometry.templates import hex_corner_jacobians
from kneeprep.geometry.untangle import corner_sj_min, element_score, untangle


def _block(nx, ny, nz, h=(1.0, 1.0, 1.0)):
    """Structured block of hex8 (C3D8 order) with nx x ny x nz elements of size h [mm]."""
    g = np.stack(np.meshgrid(np.arange(nx + 1) * h[0], np.arange(ny + 1) * h[1],
                             np.arange(nz + 1) * h[2], indexing="ij"), -1).reshape(-1, 3)
    idx = np.arange(len(g)).reshape(nx + 1, ny + 1, nz + 1)
    el = []
    for i in range(nx):
        for j in range(ny):
            for k in range(nz):
                b = [idx[i, j, k], idx[i + 1, j, k], idx[i + 1, j + 1, k], idx[i, j + 1, k]]
                t = [idx[i, j, k + 1], idx[i + 1, j, k + 1], idx[i + 1, j + 1, k + 1],
                     idx[i, j + 1, k + 1]]
                el.append(b + t)
    return g.astype(float), np.array(el), idx


def _n_inv(X, el):
    return int((hex_quality(X, el)["jacobian"] <= 0).sum())


def test_interior_node_pushed_through_a_face_is_pulled_back():
    X, el, idx = _block(2, 2, 2)
    c = idx[1, 1, 1]
    X[c] = [1.2, 0.9, 2.6]  # beyond the top face: the 8 elements around it fold
    assert _n_inv(X, el) > 0
    bnd = np.ones(len(X), bool); bnd[c] = False
    Y, info = untangle(X, el, {}, fixed=bnd)
    assert info["n_inverted_before"] > 0 and info["n_inverted_after"] == 0
    assert _n_inv(Y, el) == 0
    assert np.array_equal(Y[bnd], X[bnd])  # fixed nodes untouched
    assert np.all((Y[c] > 0) & (Y[c] < 2))  # back inside the block


def test_boundary_nodes_slide_on_their_target():
    X, el, idx = _block(4, 4, 2, h=(1.0, 1.0, 0.5))
    top = idx[:, :, -1].ravel()
    fold = idx[2, 2, -1]
    X[fold, 0] += 1.4  # dragged past its +x neighbour: folded top face
    assert _n_inv(X, el) > 0
    plane = lambda p: (np.column_stack([p[:, 0], p[:, 1], np.full(len(p), 1.0)]),)  # noqa
    rim = np.zeros(len(X), bool)
    rim[idx[[0, -1]].ravel()] = True; rim[idx[:, [0, -1]].ravel()] = True
    rim[idx[:, :, 0].ravel()] = True
    inner_top = np.setdiff1d(top, np.flatnonzero(rim))
    Y, info = untangle(X, el, {"top": (inner_top, plane)}, fixed=rim)
    assert info["n_inverted_after"] == 0 and _n_inv(Y, el) == 0
    assert np.allclose(Y[top, 2], 1.0, atol=1e-12)  # still exactly on the target plane
    assert np.array_equal(Y[rim], X[rim])


def test_unfixable_tangle_is_reported_not_hidden():
    X, el, idx = _block(1, 1, 1)
    X[idx[1, 1, 1]] = [0.2, 0.2, -0.5]  # a corner below the bottom face, every node fixed
    n0 = _n_inv(X, el)
    Y, info = untangle(X, el, {}, fixed=np.ones(len(X), bool))
    assert info["n_inverted_after"] == n0 == 1 and np.array_equal(X, Y)


def test_compiled_metrics_match_numpy():
    rng = np.random.default_rng(3)
    X, el, _ = _block(3, 2, 2)
    X = X + rng.normal(0, 0.2, X.shape)
    sj = corner_sj_min(X, el.astype(np.int64))
    assert np.allclose(sj, hex_corner_jacobians(X, el).min(1), atol=1e-12)
    q = hex_quality(X, el)
    sc = element_score(X, el.astype(np.int64), 5.0)
    assert np.allclose(sc, np.minimum(sj, 5.0 / q["aspect_ratio"]), atol=1e-12)

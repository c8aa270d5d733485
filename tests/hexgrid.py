"""Structured hex blocks shaped like a meniscus grid, for the meniscus-horn and horn-tip tests
(node grid G[k, j, i] as kneeprep.geometry.meniscus_fit.meniscus_grid: height k, radial j,
station i)."""
import numpy as np


def block(nc=12, nr=4, nh=2, dx=1.0, dz=0.5, dy=0.25):
    """Straight structured block: station i at x = i dx, radial j at z = j dz, height k at y."""
    G = np.arange((nh + 1) * (nr + 1) * (nc + 1)).reshape(nh + 1, nr + 1, nc + 1)
    k, j, i = np.meshgrid(np.arange(nh + 1), np.arange(nr + 1), np.arange(nc + 1), indexing="ij")
    X = np.zeros((G.size, 3))
    X[G.ravel(), 0] = (i * dx).ravel(); X[G.ravel(), 1] = (k * dy).ravel()
    X[G.ravel(), 2] = (j * dz).ravel()
    return X, G


def hexes(G):
    """Hex8 elements (m, 8) of the node grid G."""
    nh, nr, nc = G.shape[0] - 1, G.shape[1] - 1, G.shape[2] - 1
    el = []
    for k in range(nh):
        for j in range(nr):
            for i in range(nc):
                el.append([G[k, j, i], G[k, j + 1, i], G[k, j + 1, i + 1], G[k, j, i + 1],
                           G[k + 1, j, i], G[k + 1, j + 1, i], G[k + 1, j + 1, i + 1],
                           G[k + 1, j, i + 1]])
    return np.array(el)

"""Noise-stable control points for the menisci's non-rigid registration (S8-H4).

:func:`kneeprep.geometry.morph.nonrigid` picks its RBF control points in every iteration as
one boundary node per cube of side max(sigma / 2.5, h), the cubes anchored at the *current*
node positions' minimum corner.  A 1e-3 mm change of the target moves the aligned template by
~0.02 mm, enough to move a node across a cube face, so the subset (and through it the fitted
displacement field) differs from seed to seed from the first iteration on (S8-H1).

:class:`StableControls` (``morph.MENISCUS_NONRIGID_STABLE``, on since S9-H1) offers two changes:

* ``STABLE_SUBSETS`` (off): the subsets are chosen once, on the template's *own* node
  positions (template frame, the same on every run), with the cube sides and kernel widths
  computed in that frame by the same formulas as the registration's (so a control point is the
  same template node on every seed); ``STABLE_SUBSETS_ALIGNED`` (off): on the aligned template;
  neither: the registration's own per-iteration subsets;
* ``STABLE_AVERAGE`` > 0 (0.5): the displacement given to a control point is a Gaussian
  weighted mean of the displacements of the used boundary nodes around it (width
  ``STABLE_AVERAGE`` x the cube side, only nodes whose normal is within 60 deg of the control
  point's, so the upper and lower faces of the thin meniscus are not mixed): one flipped
  nearest-vertex correspondence then moves the field by a fraction instead of all of it.

The module values are the best measured setting of the option (docs/meshing.md, S8-H4): it cuts
the registration's seed-to-seed swing; on its own it made lenhart2015's exact meshes worse (S8-H4).
Since S9-H1 it is on by default, with ``morph.MENISCUS_NONRIGID_CLOSEST``, the aspect-ratio
refinement (``face_fit_max.MENISCUS_AR_FIT``), the meniscus settings of the worst-sample
refinement (``face_fit_max.MAX_FIT_MENISCUS_*``), ``meniscus_tip.TIP_MAX_MM`` 1.5 and
``MeshParams.meniscus_horn_cap`` 0.3: the 6 exact meniscus meshes meet every target, the 18
noisy ones (1e-3 mm, seeds 0-2) miss 3 targets instead of 23 (docs/meshing.md, S9-H1).
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

#: choose the control subsets on the template's own node positions (else: on the current ones)
STABLE_SUBSETS = False
#: with STABLE_SUBSETS off: choose each iteration's subset on the boundary nodes' positions
#: at the start of the registration (the aligned template) instead of the current ones
STABLE_SUBSETS_ALIGNED = False
#: width of the displacement average at a control point, in cube sides (0 = the node's own)
STABLE_AVERAGE = 0.5
#: the average applies in the first this many iterations only (None: all); the later ones give
#: each control point its own displacement
STABLE_AVERAGE_ITERS: int | None = None
#: normals of averaged nodes must be within acos(STABLE_AVERAGE_COS) of the control point's
STABLE_AVERAGE_COS = 0.5
#: at most this many control points per iteration (as the registration)
MAX_CONTROLS = 400


def cube_subsample(pts: np.ndarray, side: float) -> np.ndarray:
    """Indices (sorted) of the first point of every occupied cube of side ``side`` (cubes
    anchored at the points' minimum corner); the same rule as ``morph._subsample``."""
    pts = np.asarray(pts, float)
    key = np.floor((pts - pts.min(0)) / side).astype(np.int64)
    _, first = np.unique(key, axis=0, return_index=True)
    return np.sort(first)


def schedule(diag: float, h: float, n_it: int, sigma_start: float, sigma_end: float):
    """The registration's kernel widths and cube sides for a template of bounding-box
    diagonal ``diag`` and median edge ``h`` (the formulas of ``morph.nonrigid``)."""
    s0 = sigma_start * diag
    s1 = min(max(sigma_end * h, 1e-3), s0)
    sig = s0 * (s1 / s0) ** (np.arange(n_it) / max(n_it - 1, 1))
    side = np.maximum(sig / 2.5, h)
    return sig, side


class StableControls:
    """Per-iteration control point subsets of the boundary nodes ``bnd`` chosen on the
    reference positions ``ref`` (n, 3; the template's own nodes), and the control
    displacements.

    ``edges`` (m, 2) node pairs give the reference median edge length; ``scale`` (current
    frame / reference frame) converts the averaging width to the current frame.
    """

    def __init__(self, ref: np.ndarray, bnd: np.ndarray, edges: np.ndarray, n_it: int,
                 sigma_start: float, sigma_end: float, subsets: bool | None = None,
                 average: float | None = None, scale: float = 1.0):
        ref = np.asarray(ref, float)
        self.subsets = STABLE_SUBSETS if subsets is None else subsets
        self.average = STABLE_AVERAGE if average is None else average
        diag = float(np.linalg.norm(ref.max(0) - ref.min(0)))
        h = float(np.median(np.linalg.norm(ref[edges[:, 0]] - ref[edges[:, 1]], axis=1)))
        _, self.side_ref = schedule(diag, h, n_it, sigma_start, sigma_end)
        self.scale = float(scale)
        R = ref[bnd]
        self.sets = [cube_subsample(R, s) for s in self.side_ref]
        self.Y0 = None

    def controls(self, it: int, Y: np.ndarray, Yn: np.ndarray, disp: np.ndarray,
                 use: np.ndarray, side: float):
        """Control points (k, 3) and their displacements (k, 3) of iteration ``it``.

        Y, Yn, disp, use: current boundary node positions, normals, displacements and the
        mask of nodes that have one; ``side``: this iteration's cube side (current frame),
        used when the subsets are not the stable ones.
        """
        if self.subsets:
            ci = self.sets[it]
            ci = ci[use[ci]]
            cw = self.side_ref[it] * self.scale
        elif STABLE_SUBSETS_ALIGNED:
            if self.Y0 is None:
                self.Y0 = np.array(Y, float)
            ci = cube_subsample(self.Y0, side)
            ci = ci[use[ci]]
            cw = side
        else:
            ci = np.flatnonzero(use)[cube_subsample(Y[use], side)]
            cw = side
        if len(ci) > MAX_CONTROLS:
            ci = ci[np.linspace(0, len(ci) - 1, MAX_CONTROLS).astype(int)]
        if self.average <= 0 or (STABLE_AVERAGE_ITERS is not None
                                 and it >= STABLE_AVERAGE_ITERS):
            return Y[ci], disp[ci]
        return Y[ci], averaged(Y, Yn, disp, use, ci, self.average * cw)


def averaged(Y: np.ndarray, Yn: np.ndarray, disp: np.ndarray, use: np.ndarray,
             ci: np.ndarray, width: float, cos_min: float | None = None) -> np.ndarray:
    """Gaussian (std ``width``) weighted mean of ``disp`` over the used nodes within 2 x
    ``width`` of each node ``ci`` whose normal is within acos(cos_min) of its normal (the
    node itself always counts)."""
    cos_min = STABLE_AVERAGE_COS if cos_min is None else cos_min
    u = np.flatnonzero(use)
    tree = cKDTree(Y[u])
    out = np.empty((len(ci), 3))
    for r, c in enumerate(ci):
        nb = u[tree.query_ball_point(Y[c], 2.0 * width)]
        nb = nb[(Yn[nb] @ Yn[c]) > cos_min]
        if c not in nb:
            nb = np.append(nb, c)
        w = np.exp(-((Y[nb] - Y[c]) ** 2).sum(1) / (2.0 * width * width))
        out[r] = (w[:, None] * disp[nb]).sum(0) / w.sum()
    return out


def diag_of(pts: np.ndarray) -> float:
    """Bounding-box diagonal of ``pts``."""
    pts = np.asarray(pts, float)
    return float(np.linalg.norm(pts.max(0) - pts.min(0)))

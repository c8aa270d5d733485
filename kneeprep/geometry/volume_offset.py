"""The boundary of a morphed hex mesh offset along its normals to the target's volume (S12-V).

A hex mesh whose boundary nodes lie on a closed target surface holds less than the target where
the surface is convex (each boundary quad is a chord of the surface) and where the target has
features thinner than an element that the mesh leaves out (the rim sliver of a label-map plate
given to the side wall).  On the sample's closed patellar cartilage that deficit is 1.7-2.5 % of
the volume, at the 2 % target, while the boundary is a mean 0.05 mm from the target.

:func:`offset_to_volume` moves every boundary node along the mesh's outward node normal by one
common distance ``delta`` [mm], chosen so the mesh volume equals the target's (the volume is
linear in ``delta`` to first order; its slope is measured), at most ``cap`` in either direction.
The offset is kept only when no target the mesh met before is lost and either fewer targets
are unmet or the volume error is smaller; otherwise half of it is tried, three times.  Interior
nodes do not move, so the boundary layer of elements takes the offset (0.015 mm on the sample's
exact patellar mesh, whose shortest edge is 0.18 mm).
"""
from __future__ import annotations

import numpy as np

from kneeprep.geometry.quality import hex_volumes


def node_normals(X: np.ndarray, quads: np.ndarray) -> np.ndarray:
    """(n, 3) unit normals at the nodes of ``quads`` (k, 4) (the sum of the incident quads' area
    vectors, half the cross product of the diagonals), zero rows for other nodes; the quads'
    own orientation (outward for the templates' boundary faces)."""
    q = np.asarray(quads, np.int64)
    a = 0.5 * np.cross(X[q[:, 2]] - X[q[:, 0]], X[q[:, 3]] - X[q[:, 1]])
    N = np.zeros_like(X, dtype=float)
    for k in range(4):
        np.add.at(N, q[:, k], a)
    L = np.linalg.norm(N, axis=1)
    ok = L > 0
    N[ok] /= L[ok][:, None]
    return N


def targets_unmet(X, elements, faces, params, volume_target) -> tuple[set, float]:
    """(names of the mesh-stage targets not met, volume error) of nodes X; ``faces``
    [(quads, Surface)] the boundary quads and the surfaces they are measured against (3 x 3
    samples per quad, exact closest points)."""
    from kneeprep.geometry.morph import _quad_samples, hex_metrics, target_checks
    q = hex_metrics(X, elements)
    sj = q["scaled_jacobian"]
    d = np.concatenate([s.closest(_quad_samples(X, qq), exact=True)[1] for qq, s in faces
                        if len(qq)])
    verr = float(q["volume"].sum() / volume_target - 1.0)
    checks = target_checks(int((q["jacobian"] <= 0).sum()), float(sj.min()),
                           float(np.quantile(sj, 0.01)), float(q["aspect_ratio"].max()),
                           float(d.mean()), float(d.max()), verr, params)
    return {k for k, ok in checks.items() if not ok}, verr


def offset_to_volume(X, elements, faces, volume_target: float, params, cap: float,
                     halvings: int = 3):
    """Nodes X (n, 3) with the boundary (the quads of ``faces`` [(quads, Surface)]) offset
    along its outward normals toward ``volume_target`` [mm^3] (module docstring), and an info
    dict: ``delta_mm`` (0 when refused), ``delta_wanted_mm``, ``volume_error_before`` /
    ``_after``, ``unmet_before`` / ``_after``, ``tries``."""
    X = np.asarray(X, float)
    quads = np.concatenate([np.asarray(q, np.int64) for q, _ in faces if len(q)])
    N = node_normals(X, quads)
    v0 = float(hex_volumes(X, elements).sum())
    eps = 1e-3
    slope = (float(hex_volumes(X + eps * N, elements).sum()) - v0) / eps  # mm^3 per mm
    unmet0, verr0 = targets_unmet(X, elements, faces, params, volume_target)
    info = dict(delta_mm=0.0, delta_wanted_mm=0.0, volume_error_before=verr0,
                volume_error_after=verr0, unmet_before=sorted(unmet0),
                unmet_after=sorted(unmet0), tries=0)
    if not slope > 0:
        info["refused"] = "the boundary normals do not enclose the volume (slope <= 0)"
        return X, info
    want = (volume_target - v0) / slope
    info["delta_wanted_mm"] = float(want)
    delta = float(np.clip(want, -cap, cap))
    for t in range(halvings + 1):
        Y = X + delta * N
        unmet, verr = targets_unmet(Y, elements, faces, params, volume_target)
        info["tries"] = t + 1
        if unmet <= unmet0 and (len(unmet) < len(unmet0) or abs(verr) < abs(verr0)):
            info.update(delta_mm=delta, volume_error_after=verr, unmet_after=sorted(unmet))
            return Y, info
        delta *= 0.5
    info["refused"] = "every offset tried lost a target or did not reduce the volume error"
    return X, info

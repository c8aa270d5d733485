"""Ligament springs: the Blankevoort (1991) tension-only law and spring construction.

Law (strain ``e = L / L0 - 1``, stiffness ``k`` in N per unit strain, *linear-limit* strain
``e_l``; Blankevoort L., Huiskes R. 1991, J Biomech Eng 113:263-269)::

    F = 0                      e <= 0
    F = k e^2 / (4 e_l)        0 < e <= 2 e_l
    F = k (e - e_l)            e > 2 e_l

OpenSim's ``Blankevoort1991Ligament`` writes the same curve with a *transition* strain
``e_t = 2 e_l`` (default 0.06, i.e. ``e_l = 0.03``).  kneeprep stores ``e_l`` (``Spring.linear_strain``)
and converts explicitly with :func:`transition_strain` / :func:`linear_limit_strain`.

Damping (Model contract): ``F_d = c_d k de/dt`` while ``e > 0`` and ``de/dt > 0``; ``c_d`` [s].
OpenSim's ``damping_coefficient`` c [N per unit strain rate] corresponds to ``c = c_d k``
(OpenSim additionally fades damping in over 0 < e < 0.01 with a smooth step).
"""
from __future__ import annotations

import numpy as np

from ..errors import KneeprepError
from .model import Endpoint, Spring


def transition_strain(linear_strain: float) -> float:
    """OpenSim ``transition_strain`` e_t = 2 e_l for a kneeprep linear-limit strain e_l [-]."""
    return 2.0 * float(linear_strain)


def linear_limit_strain(transition: float) -> float:
    """kneeprep linear-limit strain e_l = e_t / 2 from an OpenSim transition strain [-]."""
    return 0.5 * float(transition)


def blankevoort_force(strain, k, e_l):
    """Blankevoort spring force.

    Parameters
    ----------
    strain : array_like, any shape
        Engineering strain e = L/L0 - 1 [-].
    k : float or array_like broadcastable to ``strain``
        Linear stiffness [N per unit strain].
    e_l : float or array_like
        Linear-limit strain [-] (> 0); the toe region runs to 2 e_l.

    Returns
    -------
    ndarray, shape of ``strain``
        Tension [N], >= 0.
    """
    e = np.asarray(strain, dtype=float)
    k = np.asarray(k, dtype=float)
    e_l = np.asarray(e_l, dtype=float)
    if np.any(e_l <= 0):
        raise KneeprepError(f"blankevoort_force: linear-limit strain e_l must be > 0, got {e_l}")
    toe = k * e * e / (4.0 * e_l)
    lin = k * (e - e_l)
    return np.where(e <= 0.0, 0.0, np.where(e <= 2.0 * e_l, toe, lin))


def blankevoort_damping(strain, strain_rate, k, c_d):
    """Damping force c_d k de/dt while stretching (e > 0 and de/dt > 0), else 0 [N].

    strain [-], strain_rate [1/s], k [N/strain], c_d [s]; arrays broadcast.
    """
    e = np.asarray(strain, dtype=float)
    r = np.asarray(strain_rate, dtype=float)
    return np.where((e > 0.0) & (r > 0.0), np.asarray(c_d, float) * np.asarray(k, float) * r, 0.0)


def slack_from_reference(length_ref, reference_strain):
    """Slack length L0 = L_ref / (1 + e_ref) [mm]."""
    length_ref = np.asarray(length_ref, dtype=float)
    e = np.asarray(reference_strain, dtype=float)
    if np.any(e <= -1.0):
        raise KneeprepError(f"reference strain must be > -1, got {e}")
    return length_ref / (1.0 + e)


def _apply(T, p):
    T = np.asarray(T, float)
    return T[:3, :3] @ np.asarray(p, float) + T[:3, 3]


def spring_length(spring: Spring, poses: dict[str, np.ndarray] | None = None) -> float:
    """Straight-line length [mm] of a spring with its bodies at ``poses`` (body -> 4x4; identity
    for bodies not given, i.e. the reference pose)."""
    poses = poses or {}
    pa = _apply(poses.get(spring.a.body, np.eye(4)), spring.a.point)
    pb = _apply(poses.get(spring.b.body, np.eye(4)), spring.b.point)
    return float(np.linalg.norm(pb - pa))


def spring_strain(spring: Spring, poses: dict[str, np.ndarray] | None = None) -> float:
    """Strain L/L0 - 1 of a spring at ``poses`` [-]."""
    return spring_length(spring, poses) / spring.slack_length - 1.0


def make_bundles(structure: str, body_a: str, points_a, body_b: str, points_b, *, stiffness: float,
                 linear_strain: float = 0.03, reference_strain=None, slack_length=None,
                 reference_poses: dict[str, np.ndarray] | None = None, damping: float = 0.0,
                 estimated: bool = False, names: list[str] | None = None,
                 min_length: float = 1.0) -> list[Spring]:
    """Blankevoort springs for the bundles of one structure.

    Parameters
    ----------
    structure : str
        Anatomical structure name ("ACLam", ...); bundle names default to ``structure1..n``.
    body_a, body_b : str
        Rigid bodies of the two attachments.
    points_a, points_b : array_like (n, 3) [mm]
        Attachment points, model frame at the reference (imaged) pose, paired row by row.
    stiffness : float or (n,)
        k per bundle [N per unit strain].
    linear_strain : float
        e_l [-] (linear-limit strain, NOT OpenSim's transition strain).
    reference_strain : float or (n,), optional
        Strain of each bundle in the reference pose; L0 = L_ref / (1 + e_ref).
    slack_length : float or (n,), optional
        L0 [mm] given directly (exclusive with ``reference_strain``).
    reference_poses : dict body -> (4, 4), optional
        Pose of each body in the ligaments' reference pose when it is not the imaged pose.
    min_length : float
        Bundles shorter than this in the reference pose [mm] are rejected (zero-length ligament).

    Raises
    ------
    KneeprepError
        Mismatched point counts, zero-length bundle, both or neither of reference_strain /
        slack_length, non-positive stiffness or slack length.
    """
    pa = np.atleast_2d(np.asarray(points_a, dtype=float))
    pb = np.atleast_2d(np.asarray(points_b, dtype=float))
    if pa.shape != pb.shape or pa.shape[1] != 3:
        raise KneeprepError(f"ligament {structure}: attachment arrays must both be (n, 3), got {pa.shape} and {pb.shape}")
    n = len(pa)
    if (reference_strain is None) == (slack_length is None):
        raise KneeprepError(f"ligament {structure}: give exactly one of reference_strain or slack_length")
    poses = reference_poses or {}
    Ta, Tb = poses.get(body_a, np.eye(4)), poses.get(body_b, np.eye(4))
    L_ref = np.array([np.linalg.norm(_apply(Tb, pb[i]) - _apply(Ta, pa[i])) for i in range(n)])
    names = names or [f"{structure}{i + 1}" if n > 1 else structure for i in range(n)]
    for i in range(n):
        if L_ref[i] < min_length:
            raise KneeprepError(f"ligament {structure}: bundle {names[i]} has length {L_ref[i]:.3g} mm in the "
                                f"reference pose (< {min_length} mm): its two attachments coincide")
    if slack_length is None:
        L0 = slack_from_reference(L_ref, np.broadcast_to(reference_strain, (n,)))
    else:
        L0 = np.broadcast_to(np.asarray(slack_length, float), (n,)).copy()
    k = np.broadcast_to(np.asarray(stiffness, float), (n,))
    if np.any(k <= 0) or np.any(L0 <= 0) or linear_strain <= 0:
        raise KneeprepError(f"ligament {structure}: stiffness, slack length and linear_strain must be > 0 "
                            f"(k={k.tolist()}, L0={L0.tolist()}, e_l={linear_strain})")
    return [Spring(name=names[i], structure=structure, law="blankevoort",
                   a=Endpoint(body_a, pa[i].copy()), b=Endpoint(body_b, pb[i].copy()),
                   stiffness=float(k[i]), slack_length=float(L0[i]), linear_strain=float(linear_strain),
                   damping=float(damping), tension_only=True, estimated=bool(estimated))
            for i in range(n)]


def distribute_fibers(region_a, region_b, n_fibers: int) -> tuple[np.ndarray, np.ndarray]:
    """Spread ``n_fibers`` fibers over two attachment regions.

    Each region (several digitized points, (m, 3) mm) is ordered along its own principal
    direction (oriented to agree with the first region's), and fiber ``i`` joins the points at
    the same fractional position (i + 0.5) / n along both orderings (linear interpolation
    between neighbouring points).  A single-point region gives the same point to every fiber.

    Returns
    -------
    (n_fibers, 3), (n_fibers, 3) arrays of attachment points [mm].
    """
    if n_fibers < 1:
        raise KneeprepError(f"distribute_fibers: n_fibers must be >= 1, got {n_fibers}")
    A = np.atleast_2d(np.asarray(region_a, float))
    B = np.atleast_2d(np.asarray(region_b, float))

    def axis(P):
        if len(P) < 2:
            return None
        c = P - P.mean(axis=0)
        return np.linalg.svd(c, full_matrices=False)[2][0]

    ax_a, ax_b = axis(A), axis(B)
    if ax_a is not None and ax_b is not None and ax_a @ ax_b < 0:
        ax_b = -ax_b
    t = (np.arange(n_fibers) + 0.5) / n_fibers

    def sample(P, ax):
        if ax is None:
            return np.repeat(P[:1], n_fibers, axis=0)
        s = (P - P.mean(axis=0)) @ ax
        order = np.argsort(s)
        P = P[order]
        u = np.linspace(0.0, 1.0, len(P))
        return np.column_stack([np.interp(t, u, P[:, j]) for j in range(3)])

    return sample(A, ax_a), sample(B, ax_b)

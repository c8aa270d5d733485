"""Rigid-body kinematics and the rotation integrator (numba kernels).

Each free body is integrated in its *principal* frame: ``Q`` (3, 3) holds the
principal axes of the model inertia as columns (det +1) and ``Ip`` (3,) the
principal moments [tonne mm^2].  The state keeps the com ``c`` (3,) [mm], the
rotation ``Rp`` (3, 3) from principal to model frame and the body-frame angular
momentum ``pi`` (3,) [tonne mm^2/s].  The Model's pose (reference -> current)
is ``R = Rp Q^T``, ``t = c - R com_ref``.

Free rotation uses the symplectic splitting of Dullweber, Leimkuhler and
McLachlan (J. Chem. Phys. 107, 5840, 1997): the kinetic energy is split into
the three principal parts, each of which is an exact rotation about one body
axis; the symmetric sequence 1/2, 2/2, 3, 2/2, 1/2 is second order, conserves
the spatial angular momentum exactly and the energy to O(dt^2) without drift.
The gyroscopic term is therefore integrated exactly inside the splitting.
"""
from __future__ import annotations

import numpy as np
from numba import njit


def principal_frame(inertia: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Principal moments and axes of a (3, 3) inertia tensor [tonne mm^2].

    Returns
    -------
    Ip : (3,) principal moments (ascending).
    Q : (3, 3) columns = principal axes in the model frame, det(Q) = +1.
    """
    inertia = np.asarray(inertia, dtype=float)
    sym = 0.5 * (inertia + inertia.T)
    w, Q = np.linalg.eigh(sym)
    if np.linalg.det(Q) < 0:
        Q[:, 2] *= -1.0
    return w, Q


@njit(cache=True)
def rot_axis(i, theta):
    """(3, 3) rotation by theta [rad] about coordinate axis i."""
    c = np.cos(theta)
    s = np.sin(theta)
    R = np.eye(3)
    j = (i + 1) % 3
    k = (i + 2) % 3
    R[j, j] = c
    R[j, k] = -s
    R[k, j] = s
    R[k, k] = c
    return R


@njit(cache=True)
def _free_sub(Rp, pi, Ip, i, h):
    """Exact flow of the kinetic part pi_i^2 / (2 I_i) for time h (in place)."""
    theta = h * pi[i] / Ip[i]
    c = np.cos(theta)
    s = np.sin(theta)
    j = (i + 1) % 3
    k = (i + 2) % 3
    # Rp <- Rp @ Rot_i(theta)
    for r in range(3):
        a = Rp[r, j]
        b = Rp[r, k]
        Rp[r, j] = c * a + s * b
        Rp[r, k] = -s * a + c * b
    # pi <- Rot_i(theta)^T pi
    a = pi[j]
    b = pi[k]
    pi[j] = c * a + s * b
    pi[k] = -s * a + c * b


@njit(cache=True)
def rotate_free(Rp, pi, Ip, h):
    """Advance orientation Rp (3, 3) and body angular momentum pi (3,) by the
    free-rotation flow for time h [s] (symmetric splitting, in place)."""
    _free_sub(Rp, pi, Ip, 0, 0.5 * h)
    _free_sub(Rp, pi, Ip, 1, 0.5 * h)
    _free_sub(Rp, pi, Ip, 2, h)
    _free_sub(Rp, pi, Ip, 1, 0.5 * h)
    _free_sub(Rp, pi, Ip, 0, 0.5 * h)


@njit(cache=True)
def orthonormalize(R):
    """Re-orthonormalise a near-rotation (3, 3) in place (Gram-Schmidt on columns)."""
    for j in range(3):
        for p in range(j):
            d = R[0, j] * R[0, p] + R[1, j] * R[1, p] + R[2, j] * R[2, p]
            for r in range(3):
                R[r, j] -= d * R[r, p]
        n = np.sqrt(R[0, j] ** 2 + R[1, j] ** 2 + R[2, j] ** 2)
        for r in range(3):
            R[r, j] /= n
    # keep right-handed: column 2 = column 0 x column 1
    R[0, 2] = R[1, 0] * R[2, 1] - R[2, 0] * R[1, 1]
    R[1, 2] = R[2, 0] * R[0, 1] - R[0, 0] * R[2, 1]
    R[2, 2] = R[0, 0] * R[1, 1] - R[1, 0] * R[0, 1]


@njit(cache=True)
def omega_world(Rp, pi, Ip):
    """World angular velocity (3,) [rad/s] from body angular momentum."""
    wb0 = pi[0] / Ip[0]
    wb1 = pi[1] / Ip[1]
    wb2 = pi[2] / Ip[2]
    out = np.empty(3)
    for r in range(3):
        out[r] = Rp[r, 0] * wb0 + Rp[r, 1] * wb1 + Rp[r, 2] * wb2
    return out


@njit(cache=True)
def body_point(c, Rp, r_loc):
    """World position (3,) of a point with principal-frame offset r_loc."""
    out = np.empty(3)
    for r in range(3):
        out[r] = c[r] + Rp[r, 0] * r_loc[0] + Rp[r, 1] * r_loc[1] + Rp[r, 2] * r_loc[2]
    return out


@njit(cache=True)
def cross(a, b):
    out = np.empty(3)
    out[0] = a[1] * b[2] - a[2] * b[1]
    out[1] = a[2] * b[0] - a[0] * b[2]
    out[2] = a[0] * b[1] - a[1] * b[0]
    return out


@njit(cache=True)
def compliance(Rp, Ip, inv_m, r, n):
    """Inverse effective mass [1/tonne] of a body for a unit force along n (3,)
    applied at world offset r (3,) from the com: 1/m + (r x n)^T I^-1 (r x n)."""
    if inv_m == 0.0:
        return 0.0
    u0 = r[1] * n[2] - r[2] * n[1]
    u1 = r[2] * n[0] - r[0] * n[2]
    u2 = r[0] * n[1] - r[1] * n[0]
    s = 0.0
    for j in range(3):
        b = Rp[0, j] * u0 + Rp[1, j] * u1 + Rp[2, j] * u2
        s += b * b / Ip[j]
    return inv_m + s


def pose_matrix(c: np.ndarray, Rp: np.ndarray, Q: np.ndarray, com_ref: np.ndarray) -> np.ndarray:
    """(4, 4) Model pose (reference -> current) of a body."""
    T = np.eye(4)
    R = Rp @ Q.T
    T[:3, :3] = R
    T[:3, 3] = c - R @ com_ref
    return T


def twist_angle(R: np.ndarray, axis: np.ndarray) -> float:
    """Twist angle [rad] of rotation R (3, 3) about unit ``axis`` (swing-twist
    decomposition, range (-pi, pi])."""
    return float(_twist_angle(np.ascontiguousarray(R, dtype=np.float64), np.asarray(axis, dtype=np.float64)))


@njit(cache=True)
def _twist_angle(R, a):
    # quaternion (w, x, y, z) of R, numerically robust branch selection
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0.0:
        s = np.sqrt(tr + 1.0) * 2.0
        w = 0.25 * s
        x = (R[2, 1] - R[1, 2]) / s
        y = (R[0, 2] - R[2, 0]) / s
        z = (R[1, 0] - R[0, 1]) / s
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2.0
        w = (R[2, 1] - R[1, 2]) / s
        x = 0.25 * s
        y = (R[0, 1] + R[1, 0]) / s
        z = (R[0, 2] + R[2, 0]) / s
    elif R[1, 1] > R[2, 2]:
        s = np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2.0
        w = (R[0, 2] - R[2, 0]) / s
        x = (R[0, 1] + R[1, 0]) / s
        y = 0.25 * s
        z = (R[1, 2] + R[2, 1]) / s
    else:
        s = np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2.0
        w = (R[1, 0] - R[0, 1]) / s
        x = (R[0, 2] + R[2, 0]) / s
        y = (R[1, 2] + R[2, 1]) / s
        z = 0.25 * s
    p = x * a[0] + y * a[1] + z * a[2]
    th = 2.0 * np.arctan2(p, w)
    if th > np.pi:
        th -= 2.0 * np.pi
    elif th <= -np.pi:
        th += 2.0 * np.pi
    return th

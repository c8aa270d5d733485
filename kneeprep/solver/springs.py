"""Two-point springs: Blankevoort (1991) tension-only ligament law and linear springs.

Blankevoort law with strain e = L/L0 - 1, stiffness k [N per unit strain] and
*linear-limit* strain e_l (OpenSim's transition strain is 2 e_l)::

    F = 0                     e <= 0
    F = k e^2 / (4 e_l)       0 < e <= 2 e_l
    F = k (e - e_l)           e > 2 e_l

plus damping c_d k de/dt while stretching (de/dt > 0 and e > 0).  Stored
energy U = L0 * integral F de (used in the energy balance).
Linear: F = k (L - L0) [k in N/mm], optionally tension-only.
"""
from __future__ import annotations

import numpy as np
from numba import njit

LAW_BLANKEVOORT = 0
LAW_LINEAR = 1


@njit(cache=True)
def blankevoort_force(e, k, e_l):
    """Elastic Blankevoort force [N] at strain e (scalar)."""
    if e <= 0.0:
        return 0.0
    if e <= 2.0 * e_l:
        return k * e * e / (4.0 * e_l)
    return k * (e - e_l)


@njit(cache=True)
def blankevoort_energy_per_length(e, k, e_l):
    """Integral of the elastic Blankevoort force over strain, 0..e [N]; times L0 -> N mm."""
    if e <= 0.0:
        return 0.0
    if e <= 2.0 * e_l:
        return k * e * e * e / (12.0 * e_l)
    return 2.0 * k * e_l * e_l / 3.0 + 0.5 * k * ((e - e_l) ** 2 - e_l * e_l)


def blankevoort_force_np(strain: np.ndarray, k: float, e_l: float) -> np.ndarray:
    """Vectorised elastic Blankevoort force [N] for strains (any shape)."""
    e = np.asarray(strain, dtype=float)
    return np.where(e <= 0.0, 0.0, np.where(e <= 2.0 * e_l, k * e * e / (4.0 * e_l), k * (e - e_l)))


@njit(cache=True)
def endpoint_state(kind, idx, loc, c, Rp, v, pi, Ip, xn, vn):
    """World position and velocity of a spring/contact end.

    kind 0: point with principal-frame offset loc on rigid body idx;
    kind 1: hex node idx (global numbering)."""
    p = np.empty(3)
    u = np.empty(3)
    if kind == 1:
        for r in range(3):
            p[r] = xn[idx, r]
            u[r] = vn[idx, r]
        return p, u
    w0 = pi[idx, 0] / Ip[idx, 0]
    w1 = pi[idx, 1] / Ip[idx, 1]
    w2 = pi[idx, 2] / Ip[idx, 2]
    rr = np.empty(3)
    om = np.empty(3)
    for r in range(3):
        rr[r] = Rp[idx, r, 0] * loc[0] + Rp[idx, r, 1] * loc[1] + Rp[idx, r, 2] * loc[2]
        om[r] = Rp[idx, r, 0] * w0 + Rp[idx, r, 1] * w1 + Rp[idx, r, 2] * w2
        p[r] = c[idx, r] + rr[r]
    u[0] = v[idx, 0] + om[1] * rr[2] - om[2] * rr[1]
    u[1] = v[idx, 1] + om[2] * rr[0] - om[0] * rr[2]
    u[2] = v[idx, 2] + om[0] * rr[1] - om[1] * rr[0]
    return p, u


@njit(cache=True)
def apply_point_force(kind, idx, p, f, c, F, T, fn):
    """Add force f (3,) at world point p to rigid body idx (force + moment about
    its com) or to hex node idx."""
    if kind == 1:
        for r in range(3):
            fn[idx, r] += f[r]
        return
    rx = p[0] - c[idx, 0]
    ry = p[1] - c[idx, 1]
    rz = p[2] - c[idx, 2]
    F[idx, 0] += f[0]
    F[idx, 1] += f[1]
    F[idx, 2] += f[2]
    T[idx, 0] += ry * f[2] - rz * f[1]
    T[idx, 1] += rz * f[0] - rx * f[2]
    T[idx, 2] += rx * f[1] - ry * f[0]


@njit(cache=True, inline="always")
def _end(kind, idx, loc, c, Rp, v, pi, Ip, xn, vn):
    """Scalar form of endpoint_state: (px, py, pz, ux, uy, uz, rx, ry, rz) with
    r the offset from the body com (0 for nodes)."""
    if kind == 1:
        return xn[idx, 0], xn[idx, 1], xn[idx, 2], vn[idx, 0], vn[idx, 1], vn[idx, 2], 0.0, 0.0, 0.0
    l0 = loc[0]
    l1 = loc[1]
    l2 = loc[2]
    rx = Rp[idx, 0, 0] * l0 + Rp[idx, 0, 1] * l1 + Rp[idx, 0, 2] * l2
    ry = Rp[idx, 1, 0] * l0 + Rp[idx, 1, 1] * l1 + Rp[idx, 1, 2] * l2
    rz = Rp[idx, 2, 0] * l0 + Rp[idx, 2, 1] * l1 + Rp[idx, 2, 2] * l2
    w0 = pi[idx, 0] / Ip[idx, 0]
    w1 = pi[idx, 1] / Ip[idx, 1]
    w2 = pi[idx, 2] / Ip[idx, 2]
    ox = Rp[idx, 0, 0] * w0 + Rp[idx, 0, 1] * w1 + Rp[idx, 0, 2] * w2
    oy = Rp[idx, 1, 0] * w0 + Rp[idx, 1, 1] * w1 + Rp[idx, 1, 2] * w2
    oz = Rp[idx, 2, 0] * w0 + Rp[idx, 2, 1] * w1 + Rp[idx, 2, 2] * w2
    return (c[idx, 0] + rx, c[idx, 1] + ry, c[idx, 2] + rz,
            v[idx, 0] + oy * rz - oz * ry, v[idx, 1] + oz * rx - ox * rz, v[idx, 2] + ox * ry - oy * rx,
            rx, ry, rz)


@njit(cache=True, inline="always")
def _push(kind, idx, fx, fy, fz, rx, ry, rz, F, T, fn):
    if kind == 1:
        fn[idx, 0] += fx
        fn[idx, 1] += fy
        fn[idx, 2] += fz
        return
    F[idx, 0] += fx
    F[idx, 1] += fy
    F[idx, 2] += fz
    T[idx, 0] += ry * fz - rz * fy
    T[idx, 1] += rz * fx - rx * fz
    T[idx, 2] += rx * fy - ry * fx


@njit(cache=True)
def spring_forces(law, k, L0, e_l, c_d, tension_only, a_kind, a_idx, a_loc, b_kind, b_idx, b_loc,
                  c, Rp, v, pi, Ip, xn, vn, F, T, fn, out_force, out_length, dt):
    """Add all spring forces; write force (tension +) [N] and length [mm] per
    spring.  Returns (stored energy [N mm], damping dissipation over dt [N mm])."""
    U = 0.0
    D = 0.0
    for s in range(law.shape[0]):
        pax, pay, paz, vax, vay, vaz, rax, ray, raz = _end(a_kind[s], a_idx[s], a_loc[s], c, Rp, v, pi, Ip, xn, vn)
        pbx, pby, pbz, vbx, vby, vbz, rbx, rby, rbz = _end(b_kind[s], b_idx[s], b_loc[s], c, Rp, v, pi, Ip, xn, vn)
        d0 = pbx - pax
        d1 = pby - pay
        d2 = pbz - paz
        L = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        out_length[s] = L
        if L <= 1e-12:
            out_force[s] = 0.0
            continue
        n0 = d0 / L
        n1 = d1 / L
        n2 = d2 / L
        rate = (vbx - vax) * n0 + (vby - vay) * n1 + (vbz - vaz) * n2
        if law[s] == LAW_BLANKEVOORT:
            e = L / L0[s] - 1.0
            Fs = blankevoort_force(e, k[s], e_l[s])
            U += L0[s] * blankevoort_energy_per_length(e, k[s], e_l[s])
            edot = rate / L0[s]
            if e > 0.0 and edot > 0.0 and c_d[s] > 0.0:
                Fd = c_d[s] * k[s] * edot
                Fs += Fd
                D += Fd * rate * dt
        else:
            ext = L - L0[s]
            if tension_only[s] and ext <= 0.0:
                Fs = 0.0
            else:
                Fs = k[s] * ext
                U += 0.5 * k[s] * ext * ext
        out_force[s] = Fs
        if Fs == 0.0:
            continue
        _push(a_kind[s], a_idx[s], Fs * n0, Fs * n1, Fs * n2, rax, ray, raz, F, T, fn)
        _push(b_kind[s], b_idx[s], -Fs * n0, -Fs * n1, -Fs * n2, rbx, rby, rbz, F, T, fn)
    return U, D

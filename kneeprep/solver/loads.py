"""Loads, amplitudes and kinematic controls (numba kernels).

kinds (kneeprep.model.model.Load):
  0 force     F = vector * magnitude * amp(t) at a point moving with the body
  1 torque    T = vector * magnitude * amp(t)
  2 prescribed_rotation     twist angle of body relative to relative_to about
              axis follows magnitude * amp(t) [rad]
  3 prescribed_translation  displacement of the body point along axis relative
              to relative_to follows magnitude * amp(t) [mm]
  4 actuator  length of the connector point (body) - point_b (relative_to)
              follows L_ref - magnitude * amp(t) (shortening positive) [mm]

Controls (2-4) are enforced by a stiff critically damped penalty (PD):
``K (target - current) - C rate`` with K = m_eff (beta/dt)^2 and
C = 2 sqrt(K m_eff) (m_eff the effective mass or inertia of the controlled
DOF, beta = SolverParams.control_stiffness), a couple (rotation) or a pair of
opposite forces (translation, actuator) on the two bodies.  The remaining
five DOFs stay free.  The actuator force (tension positive) is an output.
Vectors given in a body frame rotate with that body.
"""
from __future__ import annotations

import numpy as np
from numba import njit

from .rigid import _twist_angle
from .springs import apply_point_force, endpoint_state

KIND = {"force": 0, "torque": 1, "prescribed_rotation": 2, "prescribed_translation": 3, "actuator": 4}


@njit(cache=True)
def amp_eval(amp_off, amp_t, amp_v, a, t):
    """Piecewise-linear amplitude a at total time t, constant outside its range; a < 0 -> 1."""
    if a < 0:
        return 1.0
    i0 = amp_off[a]
    i1 = amp_off[a + 1]
    if t <= amp_t[i0]:
        return amp_v[i0]
    if t >= amp_t[i1 - 1]:
        return amp_v[i1 - 1]
    lo = i0
    hi = i1 - 1
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if amp_t[mid] <= t:
            lo = mid
        else:
            hi = mid
    dtv = amp_t[hi] - amp_t[lo]
    if dtv <= 0.0:
        return amp_v[hi]
    return amp_v[lo] + (amp_v[hi] - amp_v[lo]) * (t - amp_t[lo]) / dtv


@njit(cache=True)
def _rot_world(Rp, Q, b, vec):
    """R_pose(b) @ vec with R_pose = Rp Q^T; b < 0 -> identity."""
    out = np.empty(3)
    if b < 0:
        for r in range(3):
            out[r] = vec[r]
        return out
    tmp = np.empty(3)
    for i in range(3):
        tmp[i] = Q[b, 0, i] * vec[0] + Q[b, 1, i] * vec[1] + Q[b, 2, i] * vec[2]
    for r in range(3):
        out[r] = Rp[b, r, 0] * tmp[0] + Rp[b, r, 1] * tmp[1] + Rp[b, r, 2] * tmp[2]
    return out


@njit(cache=True)
def load_forces(t, kind, body, rel, frame, vec, loc_a, loc_b, axis, magnitude, amp, active,
                gain_k, gain_c, ref_len, amp_off, amp_t, amp_v,
                c, Rp, v, pi, Ip, Q, F, T, out_value, out_force):
    """Add all active loads to F, T (world, about the com).  Writes the applied
    value and the actuator/control force per load."""
    xn = np.zeros((0, 3))
    ft = np.empty(3)
    Rrel = np.empty((3, 3))
    for l in range(kind.shape[0]):
        val = magnitude[l] * amp_eval(amp_off, amp_t, amp_v, amp[l], t)
        out_value[l] = val
        out_force[l] = np.nan
        if not active[l]:
            continue
        b = body[l]
        r_ = rel[l]
        k = kind[l]
        if k == 0 or k == 1:
            w = _rot_world(Rp, Q, frame[l], vec[l])
            for i in range(3):
                ft[i] = w[i] * val
            if k == 0:
                pa, va = endpoint_state(0, b, loc_a[l], c, Rp, v, pi, Ip, xn, xn)
                apply_point_force(0, b, pa, ft, c, F, T, xn)
            else:
                for i in range(3):
                    T[b, i] += ft[i]
        elif k == 2:
            # relative rotation R_rel = R_r^T R_b in rel's reference axes
            aw = _rot_world(Rp, Q, r_, axis[l])
            Rb = np.empty((3, 3))
            Rr = np.eye(3)
            for i in range(3):
                for j in range(3):
                    s = 0.0
                    for m in range(3):
                        s += Rp[b, i, m] * Q[b, j, m]
                    Rb[i, j] = s
            if r_ >= 0:
                for i in range(3):
                    for j in range(3):
                        s = 0.0
                        for m in range(3):
                            s += Rp[r_, i, m] * Q[r_, j, m]
                        Rr[i, j] = s
            for i in range(3):
                for j in range(3):
                    s = 0.0
                    for m in range(3):
                        s += Rr[m, i] * Rb[m, j]
                    Rrel[i, j] = s
            th = _twist_angle(Rrel, axis[l])
            err = val - th
            if err > np.pi:
                err -= 2.0 * np.pi
            elif err < -np.pi:
                err += 2.0 * np.pi
            wb = np.empty(3)
            wr = np.zeros(3)
            for i in range(3):
                wb[i] = (Rp[b, i, 0] * pi[b, 0] / Ip[b, 0] + Rp[b, i, 1] * pi[b, 1] / Ip[b, 1]
                         + Rp[b, i, 2] * pi[b, 2] / Ip[b, 2])
                if r_ >= 0:
                    wr[i] = (Rp[r_, i, 0] * pi[r_, 0] / Ip[r_, 0] + Rp[r_, i, 1] * pi[r_, 1] / Ip[r_, 1]
                             + Rp[r_, i, 2] * pi[r_, 2] / Ip[r_, 2])
            rate = (wb[0] - wr[0]) * aw[0] + (wb[1] - wr[1]) * aw[1] + (wb[2] - wr[2]) * aw[2]
            tau = gain_k[l] * err - gain_c[l] * rate
            out_force[l] = tau
            for i in range(3):
                T[b, i] += tau * aw[i]
                if r_ >= 0:
                    T[r_, i] -= tau * aw[i]
        elif k == 3:
            aw = _rot_world(Rp, Q, r_, axis[l])
            pa, va = endpoint_state(0, b, loc_a[l], c, Rp, v, pi, Ip, xn, xn)
            if r_ >= 0:
                pr, vr = endpoint_state(0, r_, loc_b[l], c, Rp, v, pi, Ip, xn, xn)
            else:
                pr = loc_b[l].copy()
                vr = np.zeros(3)
            s = 0.0
            rate = 0.0
            for i in range(3):
                s += (pa[i] - pr[i]) * aw[i]
            # velocity of the rel-frame material point currently at pa
            if r_ >= 0:
                pa2, vr = endpoint_state(0, r_, _local_of(c, Rp, r_, pa), c, Rp, v, pi, Ip, xn, xn)
            for i in range(3):
                rate += (va[i] - vr[i]) * aw[i]
            fs = gain_k[l] * (val - s) - gain_c[l] * rate
            out_force[l] = fs
            for i in range(3):
                ft[i] = fs * aw[i]
            apply_point_force(0, b, pa, ft, c, F, T, xn)
            if r_ >= 0:
                for i in range(3):
                    ft[i] = -ft[i]
                apply_point_force(0, r_, pa, ft, c, F, T, xn)
        else:
            pa, va = endpoint_state(0, b, loc_a[l], c, Rp, v, pi, Ip, xn, xn)
            if r_ >= 0:
                pb, vb = endpoint_state(0, r_, loc_b[l], c, Rp, v, pi, Ip, xn, xn)
            else:
                pb = loc_b[l].copy()
                vb = np.zeros(3)
            d = pb - pa
            L = np.sqrt(d[0] ** 2 + d[1] ** 2 + d[2] ** 2)
            if L <= 1e-12:
                continue
            n = d / L
            rate = (vb[0] - va[0]) * n[0] + (vb[1] - va[1]) * n[1] + (vb[2] - va[2]) * n[2]
            target = ref_len[l] - val
            ten = gain_k[l] * (L - target) + gain_c[l] * rate
            out_force[l] = ten
            for i in range(3):
                ft[i] = ten * n[i]
            apply_point_force(0, b, pa, ft, c, F, T, xn)
            if r_ >= 0:
                for i in range(3):
                    ft[i] = -ft[i]
                apply_point_force(0, r_, pb, ft, c, F, T, xn)


@njit(cache=True)
def _local_of(c, Rp, b, p):
    """Principal-frame offset of world point p on body b."""
    out = np.empty(3)
    for j in range(3):
        out[j] = (Rp[b, 0, j] * (p[0] - c[b, 0]) + Rp[b, 1, j] * (p[1] - c[b, 1])
                  + Rp[b, 2, j] * (p[2] - c[b, 2]))
    return out

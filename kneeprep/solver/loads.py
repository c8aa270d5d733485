"""Loads, amplitudes and kinematic controls (numba kernels).

kinds (kneeprep.model.model.Load):
  0 force     F = vector * magnitude * amp(t) at a point moving with the body
  1 torque    T = vector * magnitude * amp(t)
  2 prescribed_rotation     twist angle of body relative to relative_to about
              axis follows magnitude * amp(t) [rad]
  3 prescribed_translation  displacement of the body point along axis relative
              to relative_to follows magnitude * amp(t) [mm]
  4 actuator  length of the connector point (body) - point_b (relative_to)
              follows L_ref - magnitude * amp(t) (shortening positive) [mm],
              pulling only: where holding the target would take a push, the
              connector goes slack (tension 0) until its length is back at the target

Controls (2-4) are kinematic constraints enforced exactly on the velocities
(project_controls): after the first half kick of an increment the two bodies
get equal and opposite impulses along the constraint (couple about the axis,
force along the axis or the connector line) so that the drift lands the
controlled coordinate on its target at the end of the increment (first order
in the constraint, no accumulated error: the correction is recomputed from the
actual coordinate every increment).  The other five DOFs stay free.  The
constraint force (impulse / dt) is an output; for actuators it is the
connector tension (positive pulling the two points together).  Several
controls are satisfied together by a few Gauss-Seidel sweeps.  Vectors given
in a body frame rotate with that body.

Joint blocks (kneeprep.solver.joints): consecutive point locks
(prescribed_translation) of one joint (``block`` id >= 0, same body pair) are
solved together in each sweep, exactly: the impulses lam (k,) solve
K lam = want - J v with K = J M^-1 J^T (k x k, both bodies), so a hinge or a
slider is met in one pass whatever the coupling of its rows.  When any joint
is active, all active controls are instead solved in one global system of
the same form (_solve_all): a chain (slider -> sled -> hinge -> femur ->
knee -> tibia -> ankle line) then needs no sweeps at all.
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
def amp_slope(amp_off, amp_t, amp_v, a, t):
    """Time derivative [1/s] of amplitude a at t (0 outside its range; a < 0 -> 0)."""
    if a < 0:
        return 0.0
    i0 = amp_off[a]
    i1 = amp_off[a + 1]
    if t < amp_t[i0] or t >= amp_t[i1 - 1]:
        return 0.0
    for i in range(i0, i1 - 1):
        if amp_t[i] <= t < amp_t[i + 1]:
            dtv = amp_t[i + 1] - amp_t[i]
            if dtv <= 0.0:
                return 0.0
            return (amp_v[i + 1] - amp_v[i]) / dtv
    return 0.0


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
                ref_len, amp_off, amp_t, amp_v, c, Rp, v, pi, Ip, Q, F, T, out_value, out_force):
    """Add all active force and torque loads to F, T (world, about the com).
    Writes the applied value of every load (controls: their target)."""
    xn = np.zeros((0, 3))
    ft = np.empty(3)
    for l in range(kind.shape[0]):
        val = magnitude[l] * amp_eval(amp_off, amp_t, amp_v, amp[l], t)
        out_value[l] = val
        if kind[l] >= 2:
            continue
        out_force[l] = np.nan
        if not active[l]:
            continue
        b = body[l]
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


@njit(cache=True)
def _local_of(c, Rp, b, p):
    """Principal-frame offset of world point p on body b."""
    out = np.empty(3)
    for j in range(3):
        out[j] = (Rp[b, 0, j] * (p[0] - c[b, 0]) + Rp[b, 1, j] * (p[1] - c[b, 1])
                  + Rp[b, 2, j] * (p[2] - c[b, 2]))
    return out


@njit(cache=True)
def control_value(k, b, r_, loc_a, loc_b, axis, ref_len, c, Rp, Q):
    """Current value of a control coordinate: twist angle [rad] (k=2),
    displacement along the axis [mm] (k=3), connector shortening L_ref - L [mm] (k=4)."""
    if k == 2:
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
        Rrel = np.empty((3, 3))
        for i in range(3):
            for j in range(3):
                s = 0.0
                for m in range(3):
                    s += Rr[m, i] * Rb[m, j]
                Rrel[i, j] = s
        return _twist_angle(Rrel, axis)
    pa = np.empty(3)
    for i in range(3):
        pa[i] = c[b, i] + Rp[b, i, 0] * loc_a[0] + Rp[b, i, 1] * loc_a[1] + Rp[b, i, 2] * loc_a[2]
    pr = np.empty(3)
    if r_ >= 0:
        for i in range(3):
            pr[i] = c[r_, i] + Rp[r_, i, 0] * loc_b[0] + Rp[r_, i, 1] * loc_b[1] + Rp[r_, i, 2] * loc_b[2]
    else:
        for i in range(3):
            pr[i] = loc_b[i]
    if k == 3:
        aw = _rot_world(Rp, Q, r_, axis)
        return (pa[0] - pr[0]) * aw[0] + (pa[1] - pr[1]) * aw[1] + (pa[2] - pr[2]) * aw[2]
    d0 = pr[0] - pa[0]
    d1 = pr[1] - pa[1]
    d2 = pr[2] - pa[2]
    return ref_len - np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)


@njit(cache=True)
def _apply_impulse(b, lin, ang, inv_m, Rp, v, pi):
    """Add a linear impulse lin (3,) and an angular impulse ang (3,) (world,
    about the com) to body b."""
    if inv_m[b] == 0.0:
        return
    for i in range(3):
        v[b, i] += lin[i] * inv_m[b]
    for j in range(3):
        pi[b, j] += Rp[b, 0, j] * ang[0] + Rp[b, 1, j] * ang[1] + Rp[b, 2, j] * ang[2]


@njit(cache=True)
def _jac(b, p, n, c, rot_only):
    """Constraint Jacobian of body b for direction n at world point p:
    (lin (3,), ang (3,)) with J v = lin . v + ang . omega."""
    lin = np.zeros(3)
    ang = np.empty(3)
    if rot_only:
        for i in range(3):
            ang[i] = n[i]
        return lin, ang
    for i in range(3):
        lin[i] = n[i]
    r0 = p[0] - c[b, 0]
    r1 = p[1] - c[b, 1]
    r2 = p[2] - c[b, 2]
    ang[0] = r1 * n[2] - r2 * n[1]
    ang[1] = r2 * n[0] - r0 * n[2]
    ang[2] = r0 * n[1] - r1 * n[0]
    return lin, ang


@njit(cache=True)
def _jv(b, lin, ang, v, Rp, pi, Ip):
    """J v of body b (0 for ground / fixed handled by the caller)."""
    s = lin[0] * v[b, 0] + lin[1] * v[b, 1] + lin[2] * v[b, 2]
    for j in range(3):
        wb = pi[b, j] / Ip[b, j]
        a = Rp[b, 0, j] * ang[0] + Rp[b, 1, j] * ang[1] + Rp[b, 2, j] * ang[2]
        s += a * wb
    return s


@njit(cache=True)
def _jmj(b, lin, ang, inv_m, Rp, Ip):
    """J M^-1 J^T of body b."""
    if inv_m[b] == 0.0:
        return 0.0
    s = inv_m[b] * (lin[0] ** 2 + lin[1] ** 2 + lin[2] ** 2)
    for j in range(3):
        a = Rp[b, 0, j] * ang[0] + Rp[b, 1, j] * ang[1] + Rp[b, 2, j] * ang[2]
        s += a * a / Ip[b, j]
    return s


@njit(cache=True)
def _wanted_rate(l, k, t_next, dt, body, rel, loc_a, loc_b, axis, magnitude, amp, ref_len, amp_off, amp_t,
                 amp_v, c, Rp, Q):
    """Rate of control l [mm/s or rad/s] that reaches its target at t_next from the current value
    in one step (a twist error wrapped into (-pi, pi])."""
    target = magnitude[l] * amp_eval(amp_off, amp_t, amp_v, amp[l], t_next)
    err = target - control_value(k, body[l], rel[l], loc_a[l], loc_b[l], axis[l], ref_len[l], c, Rp, Q)
    if k == 2:
        if err > np.pi:
            err -= 2.0 * np.pi
        elif err < -np.pi:
            err += 2.0 * np.pi
    return err / dt


@njit(cache=True)
def _world_point(c, Rp, b, loc):
    out = np.empty(3)
    for i in range(3):
        out[i] = c[b, i] + Rp[b, i, 0] * loc[0] + Rp[b, i, 1] * loc[1] + Rp[b, i, 2] * loc[2]
    return out


@njit(cache=True)
def _response(b, lin, ang, inv_m, Rp, Ip):
    """Velocity change (dv (3,), domega (3,) world) of body b per unit impulse (lin, ang)."""
    dv = np.zeros(3)
    dw = np.zeros(3)
    if inv_m[b] == 0.0:
        return dv, dw
    for i in range(3):
        dv[i] = lin[i] * inv_m[b]
    for j in range(3):
        a = (Rp[b, 0, j] * ang[0] + Rp[b, 1, j] * ang[1] + Rp[b, 2, j] * ang[2]) / Ip[b, j]
        for i in range(3):
            dw[i] += Rp[b, i, j] * a
    return dv, dw


@njit(cache=True)
def _solve_block(l0, k, t_next, dt, body, rel, loc_a, loc_b, axis, magnitude, amp, amp_off, amp_t, amp_v,
                 c, Rp, v, pi, inv_m, Ip, Q, out_force, last_want):
    """Exact impulses of the k point locks l0 .. l0+k-1 of one joint (same body pair)."""
    b = body[l0]
    r_ = rel[l0]
    JL = np.zeros((k, 2, 3))     # linear Jacobian rows of body b (0) and r (1)
    JA = np.zeros((k, 2, 3))     # angular
    rhs = np.zeros(k)
    want = np.zeros(k)
    for q in range(k):
        l = l0 + q
        target = magnitude[l] * amp_eval(amp_off, amp_t, amp_v, amp[l], t_next)
        cur = control_value(3, b, r_, loc_a[l], loc_b[l], axis[l], 0.0, c, Rp, Q)
        want[q] = (target - cur) / dt
        n = _rot_world(Rp, Q, r_, axis[l])
        pa = _world_point(c, Rp, b, loc_a[l])
        la, aa = _jac(b, pa, n, c, False)
        rate = 0.0
        if inv_m[b] != 0.0:
            rate += _jv(b, la, aa, v, Rp, pi, Ip)
        for i in range(3):
            JL[q, 0, i] = la[i]
            JA[q, 0, i] = aa[i]
        if r_ >= 0:
            lr, ar = _jac(r_, pa, n, c, False)   # the locked point of r coincides with pa
            if inv_m[r_] != 0.0:
                rate -= _jv(r_, lr, ar, v, Rp, pi, Ip)
            for i in range(3):
                JL[q, 1, i] = -lr[i]
                JA[q, 1, i] = -ar[i]
        rhs[q] = want[q] - rate
    K = np.zeros((k, k))
    for j in range(k):
        dvb, dwb = _response(b, JL[j, 0], JA[j, 0], inv_m, Rp, Ip)
        dvr = np.zeros(3)
        dwr = np.zeros(3)
        if r_ >= 0:
            dvr, dwr = _response(r_, JL[j, 1], JA[j, 1], inv_m, Rp, Ip)
        for i in range(k):
            s = 0.0
            for m in range(3):
                s += JL[i, 0, m] * dvb[m] + JA[i, 0, m] * dwb[m]
                if r_ >= 0:
                    s += JL[i, 1, m] * dvr[m] + JA[i, 1, m] * dwr[m]
            K[i, j] = s
    tr = 0.0
    for i in range(k):
        tr += K[i, i]
    if tr <= 0.0:
        return
    for i in range(k):
        K[i, i] += 1e-12 * tr       # redundant locks: a least-norm-like split
    lam = np.linalg.solve(K, rhs)
    lin = np.zeros(3)
    ang = np.zeros(3)
    for q in range(k):
        for i in range(3):
            lin[i] = JL[q, 0, i] * lam[q]
            ang[i] = JA[q, 0, i] * lam[q]
        _apply_impulse(b, lin, ang, inv_m, Rp, v, pi)
        if r_ >= 0:
            for i in range(3):
                lin[i] = JL[q, 1, i] * lam[q]
                ang[i] = JA[q, 1, i] * lam[q]
            _apply_impulse(r_, lin, ang, inv_m, Rp, v, pi)
        out_force[l0 + q] += lam[q] / dt
        last_want[l0 + q] = want[q]


@njit(cache=True)
def _drop_row(K, rhs, ok, q):
    """Take row q out of the system K lam = rhs (row and column zeroed, unit diagonal, rhs 0:
    its impulse is 0) and mark it not ok."""
    for j in range(K.shape[0]):
        K[q, j] = 0.0
        K[j, q] = 0.0
    K[q, q] = 1.0
    rhs[q] = 0.0
    ok[q] = False


@njit(cache=True)
def _solve_all(t_next, dt, kind, body, rel, loc_a, loc_b, axis, magnitude, amp, active, ref_len,
               amp_off, amp_t, amp_v, c, Rp, v, pi, inv_m, Ip, Q, out_force, last_want):
    """All active controls solved together, exactly: K lam = want - J v with K = J M^-1 J^T over
    every row (prescribed motions, actuators, joint locks), so chains of joints (a hinge on a
    slider on the ground ...) are met in one pass whatever their mass ratios."""
    nl = kind.shape[0]
    idx = np.empty(nl, np.int64)
    k = 0
    for l in range(nl):
        if kind[l] >= 2 and active[l]:
            idx[k] = l
            k += 1
    if k == 0:
        return
    JL = np.zeros((k, 2, 3))
    JA = np.zeros((k, 2, 3))
    RV = np.zeros((k, 2, 3))     # velocity responses per unit impulse of the row
    RW = np.zeros((k, 2, 3))
    bb = np.empty((k, 2), np.int64)
    rhs = np.zeros(k)
    want = np.zeros(k)
    ok = np.ones(k, np.bool_)
    for q in range(k):
        l = idx[q]
        kk = kind[l]
        b = body[l]
        r_ = rel[l]
        bb[q, 0] = b
        bb[q, 1] = r_
        want[q] = _wanted_rate(l, kk, t_next, dt, body, rel, loc_a, loc_b, axis, magnitude, amp, ref_len,
                               amp_off, amp_t, amp_v, c, Rp, Q)
        pa = _world_point(c, Rp, b, loc_a[l])
        pb = pa
        if kk == 2 or kk == 3:
            n = _rot_world(Rp, Q, r_, axis[l])
        else:
            if r_ >= 0:
                pb = _world_point(c, Rp, r_, loc_b[l])
            else:
                pb = np.empty(3)
                for i in range(3):
                    pb[i] = loc_b[l, i]
            d = pb - pa
            L = np.sqrt(d[0] ** 2 + d[1] ** 2 + d[2] ** 2)
            if L <= 1e-12:
                ok[q] = False
                continue
            n = d / L
        rot_only = kk == 2
        la, aa = _jac(b, pa, n, c, rot_only)
        rate = 0.0
        if inv_m[b] != 0.0:
            rate += _jv(b, la, aa, v, Rp, pi, Ip)
        for i in range(3):
            JL[q, 0, i] = la[i]
            JA[q, 0, i] = aa[i]
        dv, dw = _response(b, la, aa, inv_m, Rp, Ip)
        for i in range(3):
            RV[q, 0, i] = dv[i]
            RW[q, 0, i] = dw[i]
        if r_ >= 0:
            lr, ar = _jac(r_, pb, n, c, rot_only)
            if inv_m[r_] != 0.0:
                rate -= _jv(r_, lr, ar, v, Rp, pi, Ip)
            for i in range(3):
                lr[i] = -lr[i]
                ar[i] = -ar[i]
                JL[q, 1, i] = lr[i]
                JA[q, 1, i] = ar[i]
            dv, dw = _response(r_, lr, ar, inv_m, Rp, Ip)
            for i in range(3):
                RV[q, 1, i] = dv[i]
                RW[q, 1, i] = dw[i]
        rhs[q] = want[q] - rate
    K = np.zeros((k, k))
    for i in range(k):
        for j in range(k):
            s = 0.0
            for si in range(2):
                bi_ = bb[i, si]
                if bi_ < 0:
                    continue
                for sj in range(2):
                    if bb[j, sj] != bi_:
                        continue
                    for m in range(3):
                        s += JL[i, si, m] * RV[j, sj, m] + JA[i, si, m] * RW[j, sj, m]
            K[i, j] = s
    tr = 0.0
    for i in range(k):
        if not ok[i] or K[i, i] <= 0.0:
            _drop_row(K, rhs, ok, i)
        tr = max(tr, K[i, i])
    for i in range(k):
        K[i, i] += 1e-12 * tr       # redundant rows: a near least-norm split
    lam = np.linalg.solve(K, rhs)
    # actuators only pull (a muscle-tendon connector): a row that would push is released (the
    # connector goes slack this increment) and the rest solved again, until none pushes
    for _it in range(k):
        released = False
        for q in range(k):
            if ok[q] and kind[idx[q]] == 4 and lam[q] < 0.0:
                _drop_row(K, rhs, ok, q)
                released = True
        if not released:
            break
        lam = np.linalg.solve(K, rhs)
    lin = np.zeros(3)
    ang = np.zeros(3)
    for q in range(k):
        if not ok[q]:
            continue
        l = idx[q]
        for si in range(2):
            bq = bb[q, si]
            if bq < 0:
                continue
            for i in range(3):
                lin[i] = JL[q, si, i] * lam[q]
                ang[i] = JA[q, si, i] * lam[q]
            _apply_impulse(bq, lin, ang, inv_m, Rp, v, pi)
        out_force[l] += lam[q] / dt
        last_want[l] = want[q]


@njit(cache=True)
def project_controls(t_next, dt, kind, body, rel, loc_a, loc_b, axis, magnitude, amp, active, ref_len,
                     amp_off, amp_t, amp_v, c, Rp, v, pi, inv_m, Ip, Q, out_force, lam_prev, rate_prev, sweeps,
                     block):
    """Impulses that make every active control reach its target at t_next
    after a drift of dt with the current velocities (in place).  Writes the
    constraint force impulse / dt per control into out_force (N, or N mm for
    rotations; actuators: tension).  Returns the work of the constraint forces
    over the increment that just ended, by the trapezoid rule (the impulse of
    increment n acts like a force lam_n / dt at time n, consistent with the
    leapfrog kinetic energy): sum 1/2 (lam_(n-1) + lam_n) rate_(n-1/2) [N mm];
    lam_prev / rate_prev are updated."""
    nl = kind.shape[0]
    last_want = np.zeros(nl)
    for l in range(nl):
        if kind[l] >= 2:
            out_force[l] = 0.0 if active[l] else np.nan
    direct = False
    for l in range(nl):
        if block[l] >= 0 and active[l]:
            direct = True
    if direct:
        # models with joints: one exact solve of all controls together (joint chains couple
        # strongly and converge slowly in Gauss-Seidel sweeps)
        _solve_all(t_next, dt, kind, body, rel, loc_a, loc_b, axis, magnitude, amp, active, ref_len,
                   amp_off, amp_t, amp_v, c, Rp, v, pi, inv_m, Ip, Q, out_force, last_want)
        sweeps = 0
    for sw in range(sweeps):
        for l in range(nl):
            k = kind[l]
            if k < 2 or not active[l]:
                continue
            if block[l] >= 0:
                if l > 0 and block[l - 1] == block[l]:
                    continue                      # solved with the block's first row
                kb = 1
                while l + kb < nl and block[l + kb] == block[l]:
                    kb += 1
                _solve_block(l, kb, t_next, dt, body, rel, loc_a, loc_b, axis, magnitude, amp, amp_off, amp_t,
                             amp_v, c, Rp, v, pi, inv_m, Ip, Q, out_force, last_want)
                continue
            b = body[l]
            r_ = rel[l]
            want = _wanted_rate(l, k, t_next, dt, body, rel, loc_a, loc_b, axis, magnitude, amp, ref_len,
                                amp_off, amp_t, amp_v, c, Rp, Q)
            # world direction and points
            if k == 2:
                n = _rot_world(Rp, Q, r_, axis[l])
                pa = np.zeros(3)
                pb = np.zeros(3)
                sign = 1.0
            elif k == 3:
                n = _rot_world(Rp, Q, r_, axis[l])
                pa = _world_point(c, Rp, b, loc_a[l])
                pb = pa
                sign = 1.0
            else:
                pa = _world_point(c, Rp, b, loc_a[l])
                if r_ >= 0:
                    pb = _world_point(c, Rp, r_, loc_b[l])
                else:
                    pb = loc_b[l].copy()
                d = pb - pa
                L = np.sqrt(d[0] ** 2 + d[1] ** 2 + d[2] ** 2)
                if L <= 1e-12:
                    continue
                n = d / L
                # shortening rate = n . (v_a - v_b): body b's point moving along +n shortens
                sign = 1.0
            rot_only = k == 2
            la, aa = _jac(b, pa, n, c, rot_only)
            rate = 0.0
            w = 0.0
            if inv_m[b] != 0.0:
                rate += _jv(b, la, aa, v, Rp, pi, Ip)
                w += _jmj(b, la, aa, inv_m, Rp, Ip)
            if r_ >= 0:
                lr, ar = _jac(r_, pb, n, c, rot_only)
                if inv_m[r_] != 0.0:
                    rate -= _jv(r_, lr, ar, v, Rp, pi, Ip)
                    w += _jmj(r_, lr, ar, inv_m, Rp, Ip)
            if w <= 0.0:
                continue
            lam = sign * (want - rate) / w
            if k == 4 and out_force[l] * dt + lam < 0.0:
                lam = -out_force[l] * dt          # actuators only pull: the total impulse stays >= 0
                if lam == 0.0:
                    continue
            for i in range(3):
                la[i] *= lam
                aa[i] *= lam
            _apply_impulse(b, la, aa, inv_m, Rp, v, pi)
            if r_ >= 0:
                lr, ar = _jac(r_, pb, n, c, rot_only)
                for i in range(3):
                    lr[i] *= -lam
                    ar[i] *= -lam
                _apply_impulse(r_, lr, ar, inv_m, Rp, v, pi)
            out_force[l] += lam / dt
            last_want[l] = want * sign
    W = 0.0
    for l in range(nl):
        if kind[l] < 2:
            continue
        lam = out_force[l] * dt if active[l] else 0.0
        W += 0.5 * (lam_prev[l] + lam) * rate_prev[l]
        lam_prev[l] = lam
        rate_prev[l] = last_want[l] if active[l] else 0.0
    return W

"""Stable time step, mass scaling and control gains.

Critical step of central differences: dt_c = 2 / omega_max.  omega_max^2 is
bounded per rigid body / hex node (Gershgorin's theorem on D^-1 M^-1/2 K M^-1/2 D,
any positive scaling D) by the sum over the stiffness terms that touch it of
k_e w_e, with w_a, w_b the inverse effective masses of the two ends for a force
along the element direction (1/m + (r x n)^T I^-1 (r x n) for a body, so
translational and rotational modes are both covered; 0 for a fixed body):
w_e = w_a + w_b between two bodies (D = M^-1/2 there; exact for one pair), and
w_e = w_self + sqrt(w_a w_b) between a body and a hex node (D = the body's there;
for one element the larger of its two end bounds is >= the exact w_a + w_b), so
a heavy body tied to many light hex nodes is not charged the nodes' 1/m:

- springs: k_e = k / L0 (Blankevoort, its largest slope) or k (linear) [N/mm];
- contact pairs: k_e = dp/dh * A_i per slave point; for a rigid slave the sum
  over all its points times ``contact_area_fraction`` (the part assumed to be
  in contact at once), re-checked during the run against the measured sum over
  the active points;
- hex bodies: H7's element bound per element (kneeprep.solver.hex.element_dt).

Damping shortens the critical step.  Per body / node the damping rate
beta = 2 zeta omega [1/s] is the step's mass-proportional damping alpha plus
sum c_e w_e over its spring dashpots, c_e = c_d k / L0 [N s/mm] (Blankevoort
damping force c_d k de/dt with e = L/L0 - 1).  Central differences with the
damping force from the lagged velocity v(n+1/2) is stable for (characteristic
polynomial of x'' + beta x' + omega^2 x = 0, Jury's test)::

    dt <= (2/omega) (sqrt(1 + zeta^2) - zeta) = 2 / (beta/2 + sqrt(omega^2 + beta^2/4))

the classical damped-oscillator bound (Belytschko, Liu & Moran, Nonlinear
Finite Elements, 2000, sec. 6.3).  The dashpot is counted whether or not the
spring is stretching (it acts only then), which is on the safe side.

dt = safety_factor * min(dt_c).  Mass scaling (Step.target_dt > 0) multiplies
the mass and inertia of every body or node whose own bound is below the target
by the factor that puts it on the target, until the target is met.  Hex
elements are scaled one by one (element density scaling, as Abaqus/Explicit's
variable mass scaling): element e below the target gets its density times
f_e = (target / dt_e)^2, and a node's mass becomes at least
sum_e f_e rho V_e / 8 over its elements, so only the small elements of a mesh
gain mass.  Nodes and hex elements are scaled first; bodies only when they
are still below the target with the scaled nodes.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import SolverError
from .contact import law_slope_estimate
from .state import Compiled


@dataclass
class StepDt:
    """Outcome of the time-step estimate of one step."""
    dt: float                 # increment used [s]
    dt_stable: float          # safety * critical step with the (scaled) masses [s]
    controlling: str          # what sets dt_stable
    omega2_static: float      # largest per-body/node omega^2 without contact [1/s^2]
    added_mass: float = 0.0   # tonne, total over bodies and nodes
    beta_static: float = 0.0  # largest damping rate beta = 2 zeta omega over bodies/nodes [1/s]
    dt_free: float = np.inf   # stable step without contact (springs, hex), capped by max_dt [s]
    scaled: list[str] = field(default_factory=list)


def _comp_np(Rp, Ip, inv_m, r, n):
    """Vectorised inverse effective mass, r, n (k, 3) world; one body."""
    if inv_m == 0.0:
        return np.zeros(len(r))
    u = np.cross(r, n) @ Rp            # principal-frame components of r x n
    return inv_m + (u * u / Ip).sum(axis=1)


def omega2_terms(comp: Compiled, contact_fraction: float | None = None):
    """Per-body and per-node omega^2 bounds and the largest contributor.

    Returns
    -------
    om_b : (nb,) 1/s^2;  om_n : (N,) 1/s^2;
    who_b, who_n : list of (omega2, name) of the largest term per body / node
    (dict node -> (omega2, name) for nodes).
    """
    prm = comp.params
    frac = prm.contact_area_fraction if contact_fraction is None else contact_fraction
    st, bd, sp, cp = comp.state, comp.bodies, comp.springs, comp.contacts
    nb = len(comp.body_names)
    om_b = np.zeros(nb)
    om_n = np.zeros(comp.n_nodes)
    who_b = [(0.0, "") for _ in range(nb)]
    who_n: dict[int, tuple[float, str]] = {}

    def add(kind, idx, val, name):
        if kind == 0:
            om_b[idx] += val
            if val > who_b[idx][0]:
                who_b[idx] = (val, name)
        else:
            om_n[idx] += val
            if val > who_n.get(idx, (0.0, ""))[0]:
                who_n[idx] = (val, name)

    def end_pos(kind, idx, loc):
        if kind == 1:
            return st.xn[idx].copy()
        return st.c[idx] + st.Rp[idx] @ loc

    def comp1(kind, idx, p, n):
        if kind == 1:
            return comp.nodes.inv_m[idx]
        return _comp_np(st.Rp[idx], bd.Ip[idx], bd.inv_m[idx], (p - st.c[idx])[None], n[None])[0]

    for s, spr in enumerate(comp.model.springs):
        pa = end_pos(sp.a_kind[s], sp.a_idx[s], sp.a_loc[s])
        pb = end_pos(sp.b_kind[s], sp.b_idx[s], sp.b_loc[s])
        d = pb - pa
        L = np.linalg.norm(d)
        if L == 0:
            continue
        n = d / L
        ke = sp.k[s] / sp.L0[s] if sp.law[s] == 0 else sp.k[s]
        wa = comp1(sp.a_kind[s], sp.a_idx[s], pa, n)
        wb = comp1(sp.b_kind[s], sp.b_idx[s], pb, n)
        # body-body: w_a + w_b (exact for the pair); with a hex node: sqrt(w_a w_b)
        cross = np.sqrt(wa * wb) if (sp.a_kind[s] == 1 or sp.b_kind[s] == 1) else None
        if cross is None:
            add(sp.a_kind[s], sp.a_idx[s], ke * (wa + wb), f"spring {spr.name}")
            add(sp.b_kind[s], sp.b_idx[s], ke * (wa + wb), f"spring {spr.name}")
            continue
        add(sp.a_kind[s], sp.a_idx[s], ke * (wa + cross), f"spring {spr.name}")
        add(sp.b_kind[s], sp.b_idx[s], ke * (wb + cross), f"spring {spr.name}")

    for q, pair in enumerate(comp.model.contacts):
        m = int(cp.master[q])
        sb = int(cp.slave_body[q])
        i0, i1 = cp.v_off[q], cp.v_off[q + 1]
        if i1 == i0:
            continue
        tab = cp.tab[cp.tab_off[q]:cp.tab_off[q + 1]]
        kp = law_slope_estimate(int(cp.law[q]), cp.lp[q], tab)
        A = cp.sv_area[i0:i1]
        nrm_ref = comp.slave_normals[q]
        if sb >= 0:
            Rs = st.Rp[sb] @ bd.Q[sb].T
            p = st.c[sb] + cp.sv_loc[i0:i1] @ st.Rp[sb].T
            n = nrm_ref @ Rs.T
            w = _comp_np(st.Rp[sb], bd.Ip[sb], bd.inv_m[sb], p - st.c[sb], n)
        else:
            nodes = cp.sv_node[i0:i1]
            p = st.xn[nodes]
            n = nrm_ref
            w = comp.nodes.inv_m[nodes].copy()
        w_m = _comp_np(st.Rp[m], bd.Ip[m], bd.inv_m[m], p - st.c[m], n)
        name = f"contact {pair.name}"
        if sb >= 0:
            total = frac * float((kp * A * (w + w_m)).sum())
            add(0, m, total, name)
            add(0, sb, total, name)
        else:
            cross = np.sqrt(w * w_m)
            add(0, m, frac * float((kp * A * (w_m + cross)).sum()), name)
            terms = kp * A * (w + cross)
            for j, nd in enumerate(cp.sv_node[i0:i1]):
                add(1, int(nd), float(terms[j]), name)
    return om_b, om_n, who_b, who_n


def critical_dt(omega2, beta=0.0):
    """Critical step [s] of central differences for x'' + beta x' + omega^2 x = 0.

    Parameters
    ----------
    omega2 : float or (n,) array, 1/s^2
    beta : float or (n,) array, damping rate 2 zeta omega [1/s] (>= 0)

    Returns
    -------
    2 / (beta/2 + sqrt(omega^2 + beta^2/4)) (= (2/omega)(sqrt(1+zeta^2) - zeta)); inf where
    both are zero.
    """
    om2 = np.asarray(omega2, dtype=float)
    b = np.asarray(beta, dtype=float)
    den = 0.5 * b + np.sqrt(om2 + 0.25 * b * b)
    with np.errstate(divide="ignore"):
        out = np.where(den > 0, 2.0 / np.where(den > 0, den, 1.0), np.inf)
    return float(out) if out.ndim == 0 else out


def damping_rates(comp: Compiled):
    """Per-body and per-node damping rate of the spring dashpots [1/s].

    beta = sum over the damped Blankevoort springs touching the body / node of
    c_e w_e, c_e = c_d k / L0 [N s/mm], w_e the inverse effective mass of the two
    ends along the spring (as in omega2_terms).  The step's mass damping alpha is
    not included (add it).

    Returns
    -------
    beta_b : (nb,) 1/s;  beta_n : (N,) 1/s
    """
    st, bd, sp = comp.state, comp.bodies, comp.springs
    beta_b = np.zeros(len(comp.body_names))
    beta_n = np.zeros(comp.n_nodes)
    for s in range(len(comp.model.springs)):
        if sp.law[s] != 0 or sp.c_d[s] <= 0.0:
            continue
        ends = []
        for kind, idx, loc in ((sp.a_kind[s], sp.a_idx[s], sp.a_loc[s]), (sp.b_kind[s], sp.b_idx[s], sp.b_loc[s])):
            p = st.xn[idx].copy() if kind == 1 else st.c[idx] + st.Rp[idx] @ loc
            ends.append((int(kind), int(idx), p))
        d = ends[1][2] - ends[0][2]
        L = np.linalg.norm(d)
        if L == 0:
            continue
        n = d / L
        w = 0.0
        for kind, idx, p in ends:
            if kind == 1:
                w += comp.nodes.inv_m[idx]
            else:
                w += _comp_np(st.Rp[idx], bd.Ip[idx], bd.inv_m[idx], (p - st.c[idx])[None], n[None])[0]
        val = sp.c_d[s] * sp.k[s] / sp.L0[s] * w
        for kind, idx, _ in ends:
            (beta_n if kind == 1 else beta_b)[idx] += val
    return beta_b, beta_n


def _mass_factor(om2, beta_s, alpha, dt_target):
    """Mass factor f making the damped critical step equal dt_target [s]:
    (alpha + beta_s/f)/2 + sqrt(om2/f + (alpha + beta_s/f)^2/4) = 2/dt_target."""
    a = 2.0 / dt_target
    return (om2 + a * beta_s) / (a * max(a - alpha, 1e-3 * a))


def _elem_factor(part) -> np.ndarray:
    """Element density factors f_e of a hex part (1 = unscaled), kept on the part."""
    f = getattr(part, "elem_factor", None)
    if f is None or len(f) != len(part.data.conn):
        f = np.ones(len(part.data.conn))
        part.elem_factor = f
    return f


def hex_element_dt(comp: Compiled) -> list[np.ndarray]:
    """Critical step (no safety factor) of every element per hex body, with the
    element density factors of mass scaling: dt_e sqrt(f_e), (m,) arrays [s]."""
    if not comp.hex_parts:
        return []
    from . import hex as hexmod
    out = []
    for part in comp.hex_parts:
        x = comp.state.xn[part.offset:part.offset + part.n]
        out.append(hexmod.element_dt(part.data, x) * np.sqrt(_elem_factor(part)))
    return out


def hex_dt(comp: Compiled) -> list[tuple[float, int]]:
    """Critical step (no safety factor, with element mass scaling) and controlling
    element per hex body; (0.0, e) when element e is inverted."""
    out = []
    for d in hex_element_dt(comp):
        bad = np.nonzero(~(d > 0.0))[0]
        e = int(bad[0]) if len(bad) else int(np.argmin(d))
        out.append((0.0 if len(bad) else float(d[e]), e))
    return out


def _scale_hex_elements(comp: Compiled, k: int, dts: np.ndarray, dt_target: float) -> int:
    """Raise the density factor of the elements of hex part k whose critical step
    ``dts`` (with their current factor, no safety factor) is below dt_target, and
    the node masses to at least sum_e f_e rho V_e / 8; returns the number scaled."""
    part = comp.hex_parts[k]
    f = _elem_factor(part)
    low = dts < dt_target
    f[low] *= (dt_target / dts[low]) ** 2 * 1.0001
    d = part.data
    m_el = np.bincount(d.conn.ravel(), weights=np.repeat(f * d.density * d.vol0 / 8.0, 8), minlength=part.n)
    sl = slice(part.offset, part.offset + part.n)
    cur = 1.0 / comp.nodes.inv_m[sl]
    comp.nodes.inv_m[sl] = 1.0 / np.maximum(cur, m_el)
    return int(low.sum())


def _scale_body(comp: Compiled, b: int, f: float):
    comp.bodies.inv_m[b] /= f
    comp.bodies.Ip[b] *= f
    # keep the angular velocity: pi scales with the inertia (the kinetic
    # energy change is booked as mass-scaling energy by the caller)
    comp.state.pi[b] *= f


def _scale_nodes(comp: Compiled, idx, f):
    comp.nodes.inv_m[idx] /= f


def reset_masses(comp: Compiled):
    """Undo any mass scaling (back to the physical masses)."""
    bd = comp.bodies
    for b in range(len(comp.body_names)):
        if comp.fixed[b]:
            continue
        cur = 1.0 / bd.inv_m[b]
        f = bd.m_phys[b] / cur
        if abs(f - 1.0) > 1e-15:
            _scale_body(comp, b, f)
    mn = comp.nodes.m_phys
    ok = mn > 0
    comp.nodes.inv_m[ok] = 1.0 / mn[ok]
    for part in comp.hex_parts:
        _elem_factor(part)[:] = 1.0


def added_mass(comp: Compiled) -> float:
    bd = comp.bodies
    free = bd.inv_m > 0
    a = float(np.sum(1.0 / bd.inv_m[free] - bd.m_phys[free]))
    ok = comp.nodes.inv_m > 0
    a += float(np.sum(1.0 / comp.nodes.inv_m[ok] - comp.nodes.m_phys[ok]))
    return a


def stable_step(comp: Compiled, target_dt: float = 0.0, fixed_dt: float = 0.0,
                step_name: str = "", check: bool = True, mass_damping: float = 0.0) -> StepDt:
    """Time step of a step: the stable step (with mass scaling to target_dt when
    given) or the user's fixed dt, checked against the stable one.

    mass_damping is the step's mass-proportional damping alpha [1/s]; it and the
    spring dashpots shorten the critical step (see the module docstring).

    Raises
    ------
    SolverError if fixed_dt exceeds the stable step (and no mass scaling is
    asked for) or an element is inverted.
    """
    sf = comp.params.safety_factor
    reset_masses(comp)
    scaled: list[str] = []
    alpha = float(mass_damping)
    if target_dt > 0 and alpha > 0 and 2.0 * sf / target_dt <= alpha:
        raise SolverError(f"step {step_name!r}: target_dt {target_dt:g} s is out of reach of mass scaling: the "
                          f"step's mass damping {alpha:g} /s alone limits the step to "
                          f"2*safety_factor/damping = {2.0 * sf / alpha:g} s")

    def zeta_note(om2, beta):
        return f", zeta {beta / (2.0 * np.sqrt(om2)):.2g}" if beta > 0 and om2 > 0 else ""

    for _ in range(6):
        om_b, om_n, who_b, who_n = omega2_terms(comp)
        bs_b, bs_n = damping_rates(comp)
        hx_el = hex_element_dt(comp)
        hx = []
        for d in hx_el:
            bad = np.nonzero(~(d > 0.0))[0]
            e = int(bad[0]) if len(bad) else int(np.argmin(d))
            hx.append((0.0 if len(bad) else float(d[e]), e))
        cands = []   # (dt, name, kind, index)
        for b in range(len(om_b)):
            if om_b[b] > 0 and not comp.fixed[b]:
                bb = alpha + bs_b[b]
                cands.append((sf * critical_dt(om_b[b], bb),
                              f"body {comp.body_names[b]} ({who_b[b][1]}{zeta_note(om_b[b], bb)})", 0, b))
        dt_n = None
        if len(om_n):
            live = om_n > 0
            dt_n = np.full(len(om_n), np.inf)
            dt_n[live] = sf * critical_dt(om_n[live], alpha + bs_n[live])
            j = int(np.argmin(dt_n))
            if np.isfinite(dt_n[j]):
                cands.append((float(dt_n[j]), f"hex node {j} ({who_n.get(j, (0, ''))[1]}"
                              f"{zeta_note(om_n[j], alpha + bs_n[j])})", 1, j))
        for part, (dte, e) in zip(comp.hex_parts, hx):
            if dte <= 0.0:
                raise SolverError(f"step {step_name!r}: hex body {part.name!r} element {e} is inverted")
            cands.append((sf * dte, f"hex body {part.name} element {e}", 2, comp.hex_parts.index(part)))
        if not cands:
            cands.append((np.inf, "no stiffness terms", -1, -1))
        dt_s, ctrl, _, _ = min(cands, key=lambda c: c[0])
        if target_dt <= 0 or dt_s >= target_dt * (1 - 1e-9):
            break
        # scale everything below the target; nodes and hex elements first (a body's
        # bound falls when the light nodes tied to it gain mass)
        low_nodes = any(dtc < target_dt and kind in (1, 2) for dtc, _, kind, _ in cands)
        for dtc, name, kind, idx in cands:
            if dtc >= target_dt or (kind == 0 and low_nodes):
                continue
            if kind == 0:
                f = _mass_factor(om_b[idx], bs_b[idx], alpha, target_dt / sf) * 1.0001
                _scale_body(comp, idx, f)
            elif kind == 1:
                bad = np.nonzero(dt_n < target_dt)[0]
                ff = np.array([_mass_factor(om_n[i], bs_n[i], alpha, target_dt / sf) for i in bad]) * 1.0001
                comp.nodes.inv_m[bad] /= ff
            elif kind == 2:
                n_el = _scale_hex_elements(comp, idx, hx_el[idx], target_dt / sf)
                name = f"{n_el} of {len(hx_el[idx])} elements of hex body {comp.hex_parts[idx].name}"
            scaled.append(name)
    om_b, om_n, _, _ = omega2_terms(comp, contact_fraction=0.0)
    bs_b, bs_n = damping_rates(comp)
    om_static = float(max(om_b.max() if len(om_b) else 0.0, om_n.max() if len(om_n) else 0.0))
    beta_static = alpha + float(max(bs_b.max() if len(bs_b) else 0.0, bs_n.max() if len(bs_n) else 0.0))
    dt = min(dt_s, comp.params.max_dt) if target_dt <= 0 else min(target_dt, dt_s)
    if fixed_dt > 0:
        if check and fixed_dt > dt_s * (1 + 1e-9):
            raise SolverError(f"step {step_name!r}: time step {fixed_dt:g} s exceeds the stable step "
                              f"{dt_s:g} s set by {ctrl} (use a smaller dt or mass scaling)")
        dt = fixed_dt
    if not np.isfinite(dt):
        raise SolverError(f"step {step_name!r}: no stiffness in the model and no dt given; set SolverParams.dt")
    dt_free = comp.params.max_dt
    if om_static > 0:
        dt_free = min(dt_free, sf * critical_dt(om_static, beta_static))
    for dte, _ in hex_dt(comp):
        dt_free = min(dt_free, sf * dte)
    return StepDt(dt=float(dt), dt_stable=float(dt_s), controlling=ctrl, omega2_static=om_static,
                  dt_free=float(dt_free), beta_static=float(beta_static),
                  added_mass=added_mass(comp), scaled=sorted(set(scaled)))

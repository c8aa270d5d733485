"""Synthetic 'measured' trials for testing the loop on the real model: the model
run with an effect the specimen does not declare, plus measurement noise; and a
dynamic drawer protocol in which rate-dependent effects (ligament damping) show."""
from __future__ import annotations

import copy

import numpy as np

from ..model.model import Amplitude, Load, Model, Step
from .effects import Effect, apply_effects, apply_output_effects
from .residuals import DOFS


def synthetic_trial(simulate_table, model, effects: list[tuple[Effect, np.ndarray]], noise_deg: float = 0.5,
                    noise_mm: float = 0.3, seed: int = 0) -> dict[str, np.ndarray]:
    """``simulate_table(model) -> table``; the hidden effects are applied to the model
    (model kind) or to the table (output kind), then Gaussian noise is added to every
    kinematics column (noise_deg to angles, noise_mm to translations)."""
    rng = np.random.default_rng(seed)
    tab = apply_output_effects(simulate_table(apply_effects(model, effects)), effects)
    for d in DOFS:
        if d in tab:
            tab[d] = tab[d] + rng.normal(0.0, noise_deg if d.endswith("_deg") else noise_mm, len(tab[d]))
    return tab


def _quintic(t0: float, t1: float, v0: float, v1: float, n: int = 11) -> tuple[np.ndarray, np.ndarray]:
    s = np.linspace(0.0, 1.0, n)
    return t0 + (t1 - t0) * s, v0 + (v1 - v0) * s ** 3 * (10 - 15 * s + 6 * s * s)


def drawer_pulse_case(model: Model, flexion_deg: list[float], force: float = 80.0, rise: float = 0.01,
                      dwell: float = 0.05, settle: float = 0.1, flex_time: float = 0.2, hold_time: float = 0.05,
                      damping: float = 500.0, axial_preload: float = 20.0, output_interval: float = 0.001,
                      distance_below_joint_line: float = 300.0, limb_mass: float | None = None,
                      limb_com_below: float = 170.0, limb_gyration: float = 120.0,
                      side: str = "right") -> tuple[Model, list[float]]:
    """A dynamic anterior-drawer protocol: at each flexion angle the tibia is flexed and
    held (quasi-static, mass damping ``damping`` [1/s]), then, with the mass damping
    off, a force step of ``+force`` [N] (quintic rise over ``rise`` s) is held ``dwell``
    s, released, held, then ``-force``, released, held.  The free ringing of the tibia
    after each step is damped only by what the model itself dissipates (ligament
    dashpots, friction), so a ligament damping coefficient c_d [s] is identifiable
    from the transients, which a quasi-static laxity test cannot show.

    Parameters
    ----------
    model : base Model (no steps yet), femur fixed, tibia free.
    flexion_deg : flexion angles [deg], one pulse train each.
    force, rise, dwell, settle, flex_time, hold_time : N, s.
    output_interval : s (the ringing of a 0.3 kg tibia on its ligaments has periods
        of ~20 ms, so the default 1 ms resolves it).

    Returns
    -------
    (Model with steps, loads and amplitudes; start times [s] of each angle's flex step).
    """
    from ..model.loads import directions
    d = directions(model, side)
    m = copy.deepcopy(model)
    name = "drawer_pulse"
    if limb_mass is not None:
        tib = m.body("tibia")
        tib.mass = float(limb_mass)
        tib.com = d["joint_line"] - limb_com_below * d["superior"]
        # slender segment along the tibial axis: transverse radius of gyration limb_gyration,
        # axial one a tenth of it
        ax = d["superior"][:, None]
        P = np.eye(3) - ax @ ax.T
        tib.inertia = limb_mass * limb_gyration ** 2 * (P + 0.01 * (ax @ ax.T))
    steps: list[Step] = []
    tf, vf = [0.0], [0.0]          # flexion [rad]
    tl, vl = [0.0], [0.0]          # drawer force factor
    t = 0.0

    def step(label, dur, damp, flex=None, load=None):
        nonlocal t
        t1 = t + dur
        for ts, vs, target in ((tf, vf, flex), (tl, vl, load)):
            if target is not None and target != vs[-1]:
                a, b = _quintic(t, t1, vs[-1], target)
                ts += list(a[1:])
                vs += list(b[1:])
            else:
                ts.append(t1)
                vs.append(vs[-1])
        steps.append(Step(label, dur, damping=damp, output_interval=output_interval))
        t = t1

    step("settle", settle, damping)
    starts = []
    for a in flexion_deg:
        tag = f"{a:g}deg"
        starts.append(t)
        step(f"flex_{tag}", flex_time, damping, flex=float(np.radians(a)))
        step(f"hold_{tag}", hold_time, damping)
        for k, (lbl, target) in enumerate((("push", 1.0), ("release", 0.0), ("pull", -1.0), ("return", 0.0))):
            step(f"{lbl}_{tag}", rise, 0.0, load=target)
            step(f"{lbl}_dwell_{tag}", dwell, 0.0)
    m.amplitudes += [Amplitude(f"{name}_flexion", np.array(tf), np.array(vf)),
                     Amplitude(f"{name}_load", np.array(tl), np.array(vl))]
    point = d["joint_line"] - distance_below_joint_line * d["superior"]
    m.loads += [Load("knee_flexion", "prescribed_rotation", "tibia", relative_to="femur", axis=d["flexion_axis"].copy(),
                     point=d["flexion_point"].copy(), magnitude=1.0, amplitude=f"{name}_flexion", frame="femur"),
                Load("drawer_anterior_force", "force", "tibia", vector=d["anterior"].copy(), point=point,
                     magnitude=float(force), amplitude=f"{name}_load", frame="tibia")]
    if axial_preload > 0:
        m.loads.append(Load("axial_preload", "force", "tibia", vector=d["superior"].copy(), point=d["joint_line"].copy(),
                            magnitude=float(axial_preload), frame="tibia"))
    m.steps += steps
    m.meta.update({"case": name, "case_kind": "drawer_pulse"})
    return m, starts

"""Stable time step with damping: spring dashpots and mass-proportional damping."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from test_solver_models import oscillator  # noqa: E402

from kneeprep.errors import SolverError  # noqa: E402
from kneeprep.model.model import Load  # noqa: E402
from kneeprep.solver.params import SolverParams  # noqa: E402
from kneeprep.solver.run import run_model  # noqa: E402
from kneeprep.solver.springs import blankevoort_force_np  # noqa: E402
from kneeprep.solver.timestep import critical_dt  # noqa: E402

SF = SolverParams().safety_factor


def _closed_form(omega, beta):
    """Critical step of central differences for x'' + beta x' + omega^2 x = 0."""
    zeta = beta / (2.0 * omega)
    return 2.0 / omega * (np.sqrt(1.0 + zeta ** 2) - zeta)


def test_critical_dt_matches_damped_oscillator_closed_form_and_recurrence():
    om = 1000.0
    for zeta in (0.0, 0.05, 1.0, 8.0):
        beta = 2 * zeta * om
        dc = critical_dt(om ** 2, beta)
        assert dc == pytest.approx(_closed_form(om, beta), rel=1e-12)

        # the solver's scheme: damping from the lagged velocity (x_n - x_{n-1}) / dt
        def grows(dt, n=3000):
            x0, x1 = 1.0, 1.0
            for _ in range(n):
                x0, x1 = x1, 2 * x1 - x0 - dt * dt * om * om * x1 - dt * beta * (x1 - x0)
                if abs(x1) > 10.0:
                    return True
            return False
        assert not grows(0.99 * dc)
        assert grows(1.01 * dc)


def test_damped_blankevoort_spring_mass_stable_step_is_closed_form():
    k, m, L, e_l, c_d, alpha = 1000.0, 1e-3, 50.0, 0.03, 0.01, 300.0
    model = oscillator(k=k, m=m, stretch=0.0, length=L, duration=0.002, interval=0.001, law="blankevoort",
                       damping=alpha, e_l=e_l)
    model.springs[0].damping = c_d
    res = run_model(model, progress=False)
    L0 = L
    omega = np.sqrt(k / L0 / m)                 # largest Blankevoort slope k / L0 over the mass
    beta = alpha + c_d * k / L0 / m             # dashpot c_d k / L0 [N s/mm] over the mass + alpha
    assert float(res.meta["step.free.dt_stable"]) == pytest.approx(SF * _closed_form(omega, beta), rel=1e-5)  # meta: 6 digits
    assert "zeta" in res.meta["step.free.controlling"]


def test_heavily_damped_blankevoort_spring_runs_and_follows_the_ode():
    """A 1 kg body pulled by 50 N against a Blankevoort spring with c_d = 0.05 s
    (zeta ~ 7.9 in the linear range): stopped with "runaway energy" when dt
    ignored the dashpot (dt was max_dt = 1e-3 s, above the damped bound 4e-4 s)."""
    from scipy.integrate import solve_ivp
    k, m, L0, e_l, c_d, F = 1000.0, 1e-3, 10.0, 0.03, 0.05, 50.0
    model = oscillator(k=k, m=m, stretch=0.0, length=L0, duration=0.3, interval=0.005, law="blankevoort",
                       e_l=e_l)
    model.springs[0].damping = c_d
    model.loads = [Load("pull", "force", "ball", vector=np.array([1.0, 0, 0]), point=np.array([L0, 0, 0]),
                        magnitude=F)]
    res = run_model(model, progress=False)
    x = res.body_poses[:, 1, 0, 3]            # displacement from the reference pose [mm]

    def rhs(t, y):
        e = y[0] / L0
        edot = y[1] / L0
        f = F - float(blankevoort_force_np(e, k, e_l))
        if e > 0 and edot > 0:
            f -= c_d * k * edot
        return [y[1], f / m]
    ref = solve_ivp(rhs, (0, res.time[-1]), [0.0, 0.0], t_eval=res.time, rtol=1e-8, atol=1e-10, method="Radau")
    x_eq = L0 * (F / k + e_l)
    np.testing.assert_allclose(x, ref.y[0], atol=0.01 * x_eq)
    assert abs(x[-1] - x_eq) < 0.005 * x_eq            # settled on the analytic equilibrium


def test_fixed_dt_above_the_damped_bound_is_refused():
    k, m, L, c_d = 1000.0, 1e-3, 50.0, 0.01
    model = oscillator(k=k, m=m, stretch=0.0, length=L, duration=0.002, law="blankevoort")
    model.springs[0].damping = c_d
    omega = np.sqrt(k / L / m)
    undamped = SF * 2.0 / omega
    with pytest.raises(SolverError, match="exceeds the stable step"):
        run_model(model, progress=False, dt=0.9 * undamped)


def test_mass_scaling_to_target_with_damping_uses_the_damped_factor():
    k, m, L, c_d, alpha = 1000.0, 1e-3, 50.0, 0.01, 50.0
    model = oscillator(k=k, m=m, stretch=0.0, length=L, duration=0.05, interval=0.025, law="blankevoort",
                       damping=alpha)
    model.springs[0].damping = c_d
    omega2 = k / L / m
    beta_s = c_d * k / L / m
    dt0 = SF * _closed_form(np.sqrt(omega2), alpha + beta_s)
    target = 2.0 * dt0
    model.steps[0].target_dt = target
    res = run_model(model, progress=False, max_dt=1.0)
    # (alpha + beta_s/f)/2 + sqrt(omega2/f + (alpha + beta_s/f)^2/4) = 2 SF / target
    a = 2.0 * SF / target
    f = (omega2 + a * beta_s) / (a * (a - alpha))
    ms = m * f
    assert SF * _closed_form(np.sqrt(k / L / ms), alpha + c_d * k / L / ms) == pytest.approx(target, rel=1e-12)
    assert float(res.energy["mass_scaling_added_mass"][-1]) == pytest.approx(m * (f * 1.0001 - 1), rel=1e-6)
    assert float(res.meta["step.free.dt"]) == pytest.approx(target, rel=1e-5)


def test_target_dt_beyond_the_mass_damping_limit_is_refused():
    model = oscillator(k=1000.0, m=1e-3, stretch=0.0, length=50.0, duration=0.05, law="blankevoort",
                       damping=300.0)
    model.steps[0].target_dt = 2.0 * SF / 300.0 * 1.01     # -alpha m v alone: dt < 2 SF / alpha
    with pytest.raises(SolverError, match="out of reach of mass scaling"):
        run_model(model, progress=False, max_dt=1.0)

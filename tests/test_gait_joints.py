"""Joints (kneeprep.solver.joints) against analytic answers: hinge pendulum period and pivot
reaction, slider motion and reaction, point-on-line constraint."""
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.special import ellipk

sys.path.insert(0, str(Path(__file__).parent))
from test_solver_models import ball, ground  # noqa: E402

from kneeprep.model.model import Load, Model, Step  # noqa: E402
from kneeprep.solver import joints  # noqa: E402
from kneeprep.solver.run import run_model  # noqa: E402

G = 9810.0  # mm/s^2


def _crossings(t, y):
    """Times of upward zero crossings of y(t) (linear interpolation)."""
    i = np.nonzero((y[:-1] < 0) & (y[1:] >= 0))[0]
    return t[i] - y[i] * (t[i + 1] - t[i]) / (y[i + 1] - y[i])


@pytest.mark.parametrize("theta0_deg", [5.0, 30.0])
def test_hinge_pendulum_period_energy_and_pivot_reaction(theta0_deg):
    """Compound pendulum: 1 kg, com 100 mm from a hinge about z, I_c = 2 t mm^2, released from
    rest at theta0.  Exact period 4 sqrt(I_O / (m g l)) K(sin^2(theta0/2)); pivot reaction at the
    bottom m g + m l w^2 with w^2 = 2 m g l (1 - cos theta0) / I_O (energy)."""
    m, l, Ic = 1e-3, 100.0, 2.0
    th = np.radians(theta0_deg)
    com = np.array([l * np.sin(th), -l * np.cos(th), 0.0])
    # hinge axis given as -z (the sign of a hinge axis must not matter)
    model = Model("pendulum", bodies=[ground(), ball("bob", mass=m, com=com, inertia=(Ic, Ic, Ic))],
                  loads=joints.hinge("pivot", "bob", None, np.zeros(3), np.array([0.0, 0.0, -1.0]), arm=40.0),
                  steps=[Step("swing", 1.6, output_interval=4e-4)], gravity=np.array([0.0, -G, 0.0]))
    rx = []

    def on_frame(comp, t):
        rx.append(joints.joint_reaction(comp, "pivot")[0])

    res = run_model(model, progress=False, dt=2e-5, on_frame=on_frame)
    I_O = Ic + m * l * l
    T_exact = 4.0 * np.sqrt(I_O / (m * G * l)) * ellipk(np.sin(th / 2) ** 2)
    P = res.body_poses[:, 1]
    c = P[:, :3, :3] @ com + P[:, :3, 3]
    angle = np.arctan2(c[:, 0], -c[:, 1])
    tc = _crossings(res.time, -angle)          # released at +theta0, swings through 0 downwards first
    periods = np.diff(tc)
    assert len(periods) >= 1
    assert periods.mean() == pytest.approx(T_exact, rel=2e-3)
    assert np.abs(angle).max() == pytest.approx(th, rel=1e-3)
    # hinge kept: pivot at the origin, axis point on the axis, motion in the x-y plane
    pivot = P[:, :3, 3]
    assert np.abs(pivot).max() < 1e-3
    axis_pt = P[:, :3, :3] @ np.array([0.0, 0.0, -40.0]) + P[:, :3, 3]
    assert np.abs(axis_pt[:, :2]).max() < 1e-3
    assert np.abs(c[:, 2]).max() < 1e-3
    # energy: balance residual within the solver's undamped-drift spec (0.5 %, issue 5) of the
    # swing energy over two periods, and the last swing reaches theta0 again
    e_swing = m * G * l * (1 - np.cos(th))
    bal = res.energy["balance"]
    assert np.abs(bal - bal[0]).max() < 5e-3 * e_swing
    last = res.time > res.time[-1] - 0.6 * T_exact
    assert np.abs(angle[last]).max() == pytest.approx(th, rel=2e-3)
    # pivot reaction at the bottom of the swing (first zero crossing of the angle)
    rx = np.array(rx)
    down = np.nonzero((angle[:-1] > 0) & (angle[1:] <= 0))[0][0]
    w2 = 2 * m * G * l * (1 - np.cos(th)) / I_O
    assert rx[down, 1] == pytest.approx(m * G + m * l * w2, rel=5e-3)
    assert abs(rx[down, 0]) < 0.02 * m * G


def test_slider_keeps_line_and_reaction_balances_the_load():
    """A 2 kg body on a slider along x, a constant force (3, 4, -5) N at a point off its com:
    it accelerates along x at Fx/m only (no rotation, no transverse motion), and the slider's
    reaction is minus the transverse force, and its moment about the slider point P balances the
    load's moment plus that of the inertial force: M = -(A - P) x F + (c - P) x (m a)."""
    m = 2e-3
    p_slide = np.array([10.0, 0.0, 0.0])
    body = ball("cart", mass=m, com=np.array([0.0, 5.0, 0.0]), inertia=(3.0, 4.0, 5.0))
    Fv = np.array([3.0, 4.0, -5.0])
    A = np.array([20.0, 15.0, 10.0])
    loads = [Load("push", "force", "cart", vector=Fv, point=A, magnitude=1.0)]
    loads += joints.slider("rail", "cart", None, p_slide, np.array([1.0, 0.0, 0.0]), arm=30.0)
    model = Model("slider", bodies=[ground(), body], loads=loads, steps=[Step("push", 0.2, output_interval=0.01)])
    reac = []

    def on_frame(comp, t):
        reac.append(joints.joint_reaction(comp, "rail"))

    res = run_model(model, progress=False, dt=1e-4, on_frame=on_frame)
    P = res.body_poses[:, 1]
    x = P[:, 0, 3]
    assert x[-1] == pytest.approx(0.5 * Fv[0] / m * res.time[-1] ** 2, rel=1e-3)
    # kept to the residual of 4 Gauss-Seidel sweeps of the first increment (~6e-6 mm here)
    assert np.abs(P[:, 1:3, 3]).max() < 1e-4
    assert np.abs(P[:, :3, :3] - np.eye(3)).max() < 1e-6
    for (F, M), T in zip(reac[1:], P[1:]):
        assert F == pytest.approx(np.array([0.0, -Fv[1], -Fv[2]]), abs=1e-6 * np.abs(Fv).max())
        Pc = p_slide + T[:3, 3]
        Ac = A + T[:3, 3]
        cc = body.com + T[:3, 3]
        M_exp = -np.cross(Ac - Pc, Fv) + np.cross(cc - Pc, np.array([Fv[0], 0.0, 0.0]))
        assert M == pytest.approx(M_exp, abs=1e-5 * 30 * np.abs(Fv).max())


def test_point_on_line_leaves_rotation_and_sliding_free():
    """A body's point held on a line along z: a torque about x spins it freely (angular
    acceleration T / I_O about the point) and a force along z moves it freely."""
    m, Ic = 1e-3, 2.0
    body = ball("b", mass=m, com=np.zeros(3), inertia=(Ic, Ic, Ic))
    loads = [Load("tz", "torque", "b", vector=np.array([1.0, 0.0, 0.0]), magnitude=50.0),
             Load("fz", "force", "b", vector=np.array([0.0, 0.0, 1.0]), point=np.zeros(3), magnitude=2.0)]
    loads += joints.point_on_line("line", "b", None, np.zeros(3), np.array([0.0, 0.0, 1.0]))
    model = Model("pol", bodies=[ground(), body], loads=loads, steps=[Step("go", 0.05, output_interval=0.005)])
    res = run_model(model, progress=False, dt=1e-5)
    P = res.body_poses[-1, 1]
    t = res.time[-1]
    ang = np.arctan2(P[2, 1], P[1, 1])
    assert ang == pytest.approx(0.5 * 50.0 / Ic * t * t, rel=1e-3)
    assert P[2, 3] == pytest.approx(0.5 * 2.0 / m * t * t, rel=1e-3)
    assert np.abs(P[:2, 3]).max() < 1e-6

"""Loads, amplitudes, steps and kinematic controls (prescribed motion, actuators)."""
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from test_solver_models import ball, ground  # noqa: E402

from kneeprep.model.model import Amplitude, Endpoint, Load, Model, Spring, Step  # noqa: E402
from kneeprep.solver.loads import amp_eval  # noqa: E402
from kneeprep.solver.rigid import twist_angle  # noqa: E402
from kneeprep.solver.run import run_model  # noqa: E402


def _rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def test_amplitude_piecewise_linear_and_held_outside():
    off = np.array([0, 3])
    t = np.array([0.1, 0.2, 0.4])
    v = np.array([1.0, 3.0, -1.0])
    assert amp_eval(off, t, v, 0, 0.0) == 1.0
    assert amp_eval(off, t, v, 0, 0.15) == pytest.approx(2.0)
    assert amp_eval(off, t, v, 0, 0.3) == pytest.approx(1.0)
    assert amp_eval(off, t, v, 0, 9.0) == -1.0
    assert amp_eval(off, t, v, -1, 0.3) == 1.0


def test_prescribed_rotation_relative_to_a_moving_body_with_other_dofs_free():
    """Body B follows 40 deg about A's (rotated) z axis relative to body A, while A
    itself is turned by a prescribed rotation about the global x axis; a spring
    keeps B's translation loaded. The twist of B relative to A tracks the target.
    (A's other rotations are free: B's reaction couple turns A a little about its
    z axis, which A's large inertia keeps small.)"""
    a = ball("A", mass=2.0, com=(0.0, 0.0, 0.0), inertia=(2000.0, 3000.0, 4000.0))
    b = ball("B", mass=1e-3, com=(30.0, 0.0, 0.0), inertia=(1.0, 1.5, 2.0))
    amps = [Amplitude("flex", np.array([0.0, 0.1, 0.3]), np.array([0.0, 0.0, 1.0])),
            Amplitude("tilt", np.array([0.0, 0.1]), np.array([0.0, 1.0]))]
    loads = [Load("tilt", "prescribed_rotation", "A", relative_to=None, axis=np.array([1.0, 0, 0]),
                  magnitude=np.radians(25.0), amplitude="tilt"),
             Load("flex", "prescribed_rotation", "B", relative_to="A", axis=np.array([0, 0, 1.0]),
                  point=np.array([0.0, 0, 0]), magnitude=np.radians(40.0), amplitude="flex")]
    spr = Spring("tether", "t", "linear", Endpoint("A", np.array([0.0, 0, 0])), Endpoint("B", np.array([30.0, 0, 0])),
                 stiffness=5.0, slack_length=28.0, tension_only=False)
    model = Model("rot", bodies=[a, b], springs=[spr], loads=loads, amplitudes=amps,
                  steps=[Step("move", 0.5, damping=50.0, output_interval=0.01)])
    res = run_model(model, progress=False)
    Ra = res.body_poses[-1, 0, :3, :3]
    Rb = res.body_poses[-1, 1, :3, :3]
    assert twist_angle(Ra, np.array([1.0, 0, 0])) == pytest.approx(np.radians(25.0), abs=2e-3)
    assert twist_angle(Ra.T @ Rb, np.array([0, 0, 1.0])) == pytest.approx(np.radians(40.0), abs=2e-4)
    # tracking during the ramp too (within a small lag)
    i = np.argmin(np.abs(res.time - 0.2))
    Ra_i, Rb_i = res.body_poses[i, 0, :3, :3], res.body_poses[i, 1, :3, :3]
    target = np.radians(40.0) * amp_eval(np.array([0, 3]), amps[0].time, amps[0].value, 0, res.time[i])
    assert twist_angle(Ra_i.T @ Rb_i, np.array([0, 0, 1.0])) == pytest.approx(target, abs=3e-3)
    assert res.load_values[-1, 1] == pytest.approx(np.radians(40.0))
    assert np.isnan(res.actuator_forces[:, :2]).all()


def test_actuator_force_equals_spring_force_in_equilibrium():
    """An actuator pulls a body along x against a linear spring by a prescribed
    excursion; its reported force equals the spring force k * excursion."""
    g = ground()
    b = ball("slider", mass=1e-3, com=(50.0, 0.0, 0.0))
    spr = Spring("s", "t", "linear", Endpoint("ground", np.array([100.0, 0, 0])),
                 Endpoint("slider", np.array([50.0, 0, 0])), stiffness=4.0, slack_length=50.0, tension_only=False)
    act = Load("quad", "actuator", "slider", point=np.array([50.0, 0, 0]), relative_to="ground",
               point_b=np.array([0.0, 0, 0]), magnitude=6.0, amplitude="exc")
    model = Model("act", bodies=[g, b], springs=[spr], loads=[act],
                  amplitudes=[Amplitude("exc", np.array([0.0, 0.1]), np.array([0.0, 1.0]))],
                  steps=[Step("pull", 0.3, damping=100.0, output_interval=0.01)])
    res = run_model(model, progress=False)
    x = res.body_poses[-1, 1, 0, 3]
    assert x == pytest.approx(-6.0, abs=1e-4)          # shortened by the excursion
    assert res.actuator_forces[-1, 0] == pytest.approx(4.0 * 6.0, rel=1e-3)
    assert res.spring_forces[-1, 0] == pytest.approx(24.0, rel=1e-3)


@pytest.mark.parametrize("locked", [False, True])
def test_actuator_only_pulls(locked):
    """An actuator asked to lengthen (negative excursion) cannot push: it goes slack, the body
    stays where the spring (at its slack length) leaves it and the actuator force is 0; when the
    target comes back below the actual length it pulls again and the force balances the spring
    (k x 3 mm).  ``locked``: the body's y and z held by a joint block, which solves all controls
    together (the other code path)."""
    g = ground()
    b = ball("slider", mass=1e-3, com=(50.0, 0.0, 0.0))
    spr = Spring("s", "t", "linear", Endpoint("ground", np.array([100.0, 0, 0])),
                 Endpoint("slider", np.array([50.0, 0, 0])), stiffness=4.0, slack_length=50.0, tension_only=False)
    loads = [Load("quad", "actuator", "slider", point=np.array([50.0, 0, 0]), relative_to="ground",
                  point_b=np.array([0.0, 0, 0]), magnitude=6.0, amplitude="exc")]
    if locked:
        loads += [Load(f"lock.{a}", "prescribed_translation", "slider", relative_to="ground", axis=ax,
                       point=np.array([50.0, 0, 0]), magnitude=0.0)
                  for a, ax in (("y", np.array([0.0, 1, 0])), ("z", np.array([0.0, 0, 1])))]
    model = Model("act", bodies=[g, b], springs=[spr], loads=loads,
                  amplitudes=[Amplitude("exc", np.array([0.0, 0.1, 0.2, 0.3]), np.array([0.0, -1.0, -1.0, 0.5]))],
                  steps=[Step("pull", 0.5, damping=100.0, output_interval=0.01)])
    res = run_model(model, progress=False)
    slack = res.time <= 0.2
    assert np.abs(res.body_poses[slack, 1, 0, 3]).max() < 1e-9       # never pushed away
    assert np.nanmax(np.abs(res.actuator_forces[slack, 0])) < 1e-9     # (frame 0: no increment yet, NaN)
    assert np.nanmin(res.actuator_forces[:, 0]) >= 0.0
    assert res.body_poses[-1, 1, 0, 3] == pytest.approx(-3.0, abs=1e-4)
    assert res.actuator_forces[-1, 0] == pytest.approx(12.0, rel=1e-3)


def test_prescribed_translation_and_body_frame_force():
    """A body turned 90 deg about z (prescribed) carries a force given in its own
    frame along its x axis, which then acts along global +y; a prescribed
    translation along global x holds x, a spring along y balances the force."""
    g = ground()
    b = ball("b", mass=1e-3, com=(0.0, 0.0, 0.0))
    loads = [Load("turn", "prescribed_rotation", "b", axis=np.array([0, 0, 1.0]), magnitude=np.pi / 2,
                  amplitude="r"),
             Load("hold_x", "prescribed_translation", "b", axis=np.array([1.0, 0, 0]), magnitude=0.0),
             Load("push", "force", "b", vector=np.array([1.0, 0, 0]), frame="b", magnitude=10.0,
                  amplitude="f", steps=["load"])]
    spr = Spring("s", "t", "linear", Endpoint("ground", np.array([0.0, -40.0, 0])), Endpoint("b", np.zeros(3)),
                 stiffness=2.0, slack_length=40.0, tension_only=False)
    amps = [Amplitude("r", np.array([0.0, 0.1]), np.array([0.0, 1.0])),
            Amplitude("f", np.array([0.15, 0.25]), np.array([0.0, 1.0]))]
    model = Model("bf", bodies=[g, b], springs=[spr], loads=loads, amplitudes=amps,
                  steps=[Step("turn", 0.15, damping=80.0, output_interval=0.01),
                         Step("load", 0.35, damping=80.0, output_interval=0.01)])
    res = run_model(model, progress=False)
    T = res.body_poses[-1, 1]
    np.testing.assert_allclose(T[:3, :3], _rz(np.pi / 2), atol=1e-4)
    assert T[1, 3] == pytest.approx(10.0 / 2.0, abs=1e-3)       # spring balances the body-frame force
    assert abs(T[0, 3]) < 1e-4 and abs(T[2, 3]) < 1e-4
    # the force is only active in step "load"
    first = res.step == 0
    assert np.abs(res.body_poses[first, 1, 1, 3]).max() < 1e-6
    assert res.load_values[-1, 2] == pytest.approx(10.0)
    # energy: the work of loads and controls is stored or dissipated. Here almost
    # all of it goes into the heavy step damping; the damping / constraint work
    # is booked to first order in dt (the residual halves with dt: 9.9, 4.9, 2.5
    # N mm for dt = 1, 0.5, 0.25 ms), hence 1 % of the work at dt = 1 ms.
    E = res.energy
    assert abs(E["balance"][-1] - E["balance"][0]) < 1e-2 * max(abs(E["external_work"]).max(), 1.0)


def test_gravity_and_step_damping_reach_static_sag():
    g = ground()
    b = ball("m", mass=2e-3, com=(0.0, 0.0, -50.0))
    spr = Spring("s", "t", "linear", Endpoint("ground", np.zeros(3)), Endpoint("m", np.array([0.0, 0, -50.0])),
                 stiffness=1.0, slack_length=50.0, tension_only=True)
    model = Model("grav", bodies=[g, b], springs=[spr], gravity=np.array([0.0, 0.0, -9810.0]),
                  steps=[Step("hang", 1.0, damping=45.0, output_interval=0.01)])   # ~critical: 2 sqrt(k/m) = 44.7
    res = run_model(model, progress=False)
    sag = -res.body_poses[-1, 1, 2, 3]
    assert sag == pytest.approx(2e-3 * 9810.0 / 1.0, rel=1e-4)
    assert res.spring_forces[-1, 0] == pytest.approx(2e-3 * 9810.0, rel=1e-4)
    E = res.energy
    # gravity work = stored + dissipated (+ ~0 kinetic)
    assert E["external_work"][-1] == pytest.approx(E["internal"][-1] + E["damping"][-1], rel=1e-3)

"""Explicit solver core: integrator, rigid bodies, springs, results IO, failure handling.

Every expected number comes from an analytic solution or an independent
integration (scipy solve_ivp of Euler's equations)."""
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from test_solver_models import ball, ground, oscillator  # noqa: E402

from kneeprep.errors import SolverError  # noqa: E402
from kneeprep.model.model import Amplitude, Endpoint, Load, Model, Spring, Step  # noqa: E402
from kneeprep.solver.results_io import read_results, write_results  # noqa: E402
from kneeprep.solver.rigid import pose_matrix  # noqa: E402
from kneeprep.solver.run import run_model  # noqa: E402
from kneeprep.solver.springs import blankevoort_force_np  # noqa: E402


def _crossings(t, x):
    """Times of upward zero crossings (linear interpolation)."""
    i = np.nonzero((x[:-1] < 0) & (x[1:] >= 0))[0]
    return t[i] - x[i] * (t[i + 1] - t[i]) / (x[i + 1] - x[i])


def test_oscillator_period_and_amplitude():
    k, m, d = 10.0, 1e-3, 2.0
    res = run_model(oscillator(k=k, m=m, stretch=d, duration=0.3, interval=2e-4), progress=False)
    x = res.body_poses[:, 1, 0, 3]
    w = np.sqrt(k / m)
    # released from rest at +d from equilibrium x = -d: x(t) = -d + d cos(w t)
    u = x + d
    tc = _crossings(res.time, u)
    period = np.diff(tc).mean()
    assert period == pytest.approx(2 * np.pi / w, rel=2e-3)
    assert 0.5 * (u.max() - u.min()) == pytest.approx(d, rel=2e-3)
    np.testing.assert_allclose(x, -d + d * np.cos(w * res.time), atol=0.02 * d)
    # the body only translates along the spring
    assert np.abs(res.body_poses[:, 1, 1:3, 3]).max() < 1e-9
    assert np.abs(res.body_poses[:, 1, :3, :3] - np.eye(3)).max() < 1e-9


def test_mass_scaling_reports_added_mass_and_slows_oscillation():
    k, m = 10.0, 1e-3
    model = oscillator(k=k, m=m, duration=0.5, interval=1e-3)
    dt_stable = 0.8 * 2 / np.sqrt(k / m)
    target = 4 * dt_stable
    model.steps[0].target_dt = target
    model.steps[0].output_interval = target
    res = run_model(model, progress=False)
    f = (target / dt_stable) ** 2
    added = float(res.energy["mass_scaling_added_mass"][-1])
    assert added == pytest.approx(m * (f - 1), rel=1e-3)
    assert float(res.meta["step.free.dt"]) == pytest.approx(target, rel=1e-6)
    # the period grows with sqrt(mass); central differences from rest follow
    # x_n = -d + d cos(w_num t_n) exactly, sin(w_num dt / 2) = w dt / 2
    w_s = np.sqrt(k / (m + added))
    h = np.diff(res.time)
    assert np.allclose(h, h[0]) and h[0] <= target      # one increment per frame here
    w_num = 2 / h[0] * np.arcsin(w_s * h[0] / 2)
    x = res.body_poses[:, 1, 0, 3]
    np.testing.assert_allclose(x, -2.0 + 2.0 * np.cos(w_num * res.time), atol=1e-6)


def test_blankevoort_static_equilibrium_under_known_loads():
    """Two bodies hang on Blankevoort springs; damped until static. One load in
    the quadratic toe, one in the linear region."""
    k, e_l, L0 = 1000.0, 0.03, 40.0
    loads_N = (20.0, 80.0)
    bodies = [ground()]
    springs, loads = [], []
    for i, F in enumerate(loads_N):
        y = 30.0 * i
        name = f"b{i}"
        bodies.append(ball(name, mass=1e-3, com=(L0, y, 0.0)))
        springs.append(Spring(f"lig{i}", "test", "blankevoort", Endpoint("ground", np.array([0.0, y, 0.0])),
                              Endpoint(name, np.array([L0, y, 0.0])), stiffness=k, slack_length=L0,
                              linear_strain=e_l, damping=0.003))
        loads.append(Load(f"pull{i}", "force", name, vector=np.array([1.0, 0, 0]), point=np.array([L0, y, 0.0]),
                          magnitude=F, amplitude="ramp"))
    model = Model("blank", bodies=bodies, springs=springs, loads=loads,
                  amplitudes=[Amplitude("ramp", np.array([0.0, 0.2]), np.array([0.0, 1.0]))],
                  steps=[Step("load", 0.6, damping=200.0, output_interval=0.01)])
    res = run_model(model, progress=False)
    for i, F in enumerate(loads_N):
        # analytic inverse of the law
        e = np.sqrt(4 * e_l * F / k) if F <= k * e_l else F / k + e_l
        L = L0 * (1 + e)
        assert res.spring_lengths[-1, i] == pytest.approx(L, abs=1e-4)
        assert res.spring_forces[-1, i] == pytest.approx(F, rel=1e-4)
        assert blankevoort_force_np(res.spring_lengths[-1, i] / L0 - 1, k, e_l) == pytest.approx(F, rel=1e-3)
        assert res.body_poses[-1, i + 1, 0, 3] == pytest.approx(L - L0, abs=1e-4)
    assert res.load_values[-1].tolist() == pytest.approx(list(loads_N))
    # quasi-static: external work = stored energy + dissipation (balance closes)
    E = res.energy
    assert abs(E["balance"][-1] - E["balance"][0]) < 1e-3 * E["external_work"][-1]


def _euler_reference(I, w0, R0, times):
    """Independent solution: body-frame Euler equations + quaternion kinematics (scipy)."""
    from scipy.integrate import solve_ivp
    from scipy.spatial.transform import Rotation

    def rhs(t, y):
        w = y[:3]
        q = y[3:]  # (x, y, z, w) scipy order
        dw = np.array([(I[1] - I[2]) * w[1] * w[2] / I[0], (I[2] - I[0]) * w[2] * w[0] / I[1],
                       (I[0] - I[1]) * w[0] * w[1] / I[2]])
        x, yq, z, s = q
        # dq/dt = 1/2 q (x) (0, w) with body-frame w
        dq = 0.5 * np.array([s * w[0] + yq * w[2] - z * w[1],
                             s * w[1] + z * w[0] - x * w[2],
                             s * w[2] + x * w[1] - yq * w[0],
                             -x * w[0] - yq * w[1] - z * w[2]])
        return np.concatenate([dw, dq])

    q0 = Rotation.from_matrix(R0).as_quat()
    sol = solve_ivp(rhs, (0, times[-1]), np.concatenate([w0, q0]), t_eval=times, rtol=1e-11, atol=1e-12,
                    method="DOP853")
    return [Rotation.from_quat(sol.y[3:, i] / np.linalg.norm(sol.y[3:, i])).as_matrix() for i in range(len(times))]


def test_free_rotation_intermediate_axis_conserves_and_matches_reference():
    from scipy.spatial.transform import Rotation
    Ib = np.array([1.0, 2.0, 3.5])   # tonne mm^2
    Rb = Rotation.from_euler("xyz", [0.4, -0.2, 0.7]).as_matrix()   # principal axes in the model frame
    body = ball("spin", mass=1e-3, com=(5.0, -3.0, 2.0))
    body.inertia = Rb @ np.diag(Ib) @ Rb.T
    model = Model("spin", bodies=[body], steps=[Step("free", 1.6, output_interval=0.02)])
    w_body0 = np.array([0.02, 10.0, 0.03])      # rad/s about the principal axes; axis 2 = intermediate
    frames = {}

    def setup(comp):
        Q = comp.bodies.Q[0]
        # principal axes from eigh may differ from Rb by column signs / order; map w to them
        w_world = Rb @ w_body0
        comp.state.pi[0] = comp.bodies.Ip[0] * (Q.T @ w_world)

    def on_frame(comp, t):
        st = comp.state
        L = st.Rp[0] @ st.pi[0]
        E = 0.5 * np.sum(st.pi[0] ** 2 / comp.bodies.Ip[0])
        frames[round(t, 9)] = (L.copy(), E)

    res = run_model(model, progress=False, dt=2e-5, setup=setup, on_frame=on_frame)
    L0, E0 = frames[0.0]
    Ls = np.array([v[0] for v in frames.values()])
    Es = np.array([v[1] for v in frames.values()])
    assert np.abs(Ls - L0).max() < 1e-9 * np.linalg.norm(L0)       # spatial angular momentum: exact
    assert np.abs(Es - E0).max() < 1e-6 * E0                        # energy: no drift
    # rotations match an independent high-accuracy integration
    ref = _euler_reference(Ib, w_body0, np.eye(3), res.time)
    err = []
    for i in range(len(res.time)):
        R_pose = res.body_poses[i, 0, :3, :3]
        R_body = Rb.T @ R_pose @ Rb          # rotation expressed in the initial principal axes
        err.append(np.linalg.norm(R_body - ref[i]))
    assert max(err) < 2e-3
    # the intermediate axis flips (the tennis-racket effect happens within the run)
    axis2 = np.array([res.body_poses[i, 0, :3, :3] @ Rb[:, 1] for i in range(len(res.time))])
    assert (axis2 @ Rb[:, 1]).min() < -0.9
    # pose is a proper rotation and the com did not move (no force)
    R = res.body_poses[-1, 0, :3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    com_now = res.body_poses[-1, 0, :3, :3] @ body.com + res.body_poses[-1, 0, :3, 3]
    np.testing.assert_allclose(com_now, body.com, atol=1e-12)


def _three_spring_model(duration):
    from scipy.spatial.transform import Rotation
    R0 = Rotation.from_euler("xyz", [0.3, -0.5, 0.9]).as_matrix()
    b = ball(mass=1e-3)
    b.inertia = R0 @ np.diag([1.0, 2.0, 3.5]) @ R0.T
    pts = [np.array(p, float) for p in [(10, 0, 0), (0, 12, 3), (-4, -5, 9)]]
    anc = [np.array(p, float) for p in [(60, 5, 0), (0, 70, -10), (-10, -20, 80)]]
    springs = []
    for i, (p, a) in enumerate(zip(pts, anc)):
        L = np.linalg.norm(a - p)
        springs.append(Spring(f"s{i}", "t", "linear", Endpoint("ground", a), Endpoint("ball", p),
                              stiffness=5.0 + 3 * i, slack_length=L - 3.0 - i, tension_only=False))
    return Model("drift", bodies=[ground(), b], springs=springs, steps=[Step("free", duration, output_interval=0.05)])


def test_energy_drift_long_undamped_run():
    """~300 periods of a rigid body tumbling on three springs (coupled translation
    and rotation): the energy balance stays within 0.5 %."""
    res = run_model(_three_spring_model(20.0), progress=False, dt=1e-3)
    E0 = res.energy["internal"][0]
    bal = res.energy["balance"]
    assert np.abs(bal - bal[0]).max() < 0.005 * E0
    # it really moved: large rotations, energy exchanged between kinetic and potential
    assert res.energy["kinetic"].max() > 0.5 * E0
    R = res.body_poses[:, 1, :3, :3]
    ang = np.degrees(np.arccos(np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    assert ang.max() > 45
    for i in range(len(R)):
        np.testing.assert_allclose(R[i] @ R[i].T, np.eye(3), atol=1e-12)


def test_results_roundtrip(tmp_path):
    res = run_model(oscillator(duration=0.01, interval=0.002), progress=False, out_dir=tmp_path)
    assert (tmp_path / "results.h5").is_file()
    assert (tmp_path / "series" / "series.pvd").is_file()
    back = read_results(tmp_path / "results.h5")
    np.testing.assert_array_equal(back.time, res.time)
    np.testing.assert_array_equal(back.body_poses, res.body_poses)
    np.testing.assert_array_equal(back.spring_forces, res.spring_forces)
    assert back.body_names == res.body_names and back.spring_names == ["s"]
    assert back.step_names == ["free"] and back.complete
    assert set(back.energy) >= {"kinetic", "internal", "external_work", "contact", "damping",
                                "mass_scaling_added_mass"}
    assert back.meta["step.free.controlling"] == res.meta["step.free.controlling"]
    write_results(back, tmp_path / "again.h5")
    again = read_results(tmp_path / "again.h5")
    np.testing.assert_array_equal(again.energy["kinetic"], res.energy["kinetic"])
    # no temporary files left behind
    assert not [p for p in tmp_path.iterdir() if ".tmp" in p.name]


def test_read_results_rejects_other_files(tmp_path):
    import h5py
    with h5py.File(tmp_path / "x.h5", "w") as f:
        f.attrs["format"] = "something"
    with pytest.raises(ValueError, match="format"):
        read_results(tmp_path / "x.h5")
    with pytest.raises(ValueError, match="not found"):
        read_results(tmp_path / "missing.h5")


def test_unstable_user_dt_refused():
    with pytest.raises(SolverError, match="exceeds the stable step"):
        run_model(oscillator(), progress=False, dt=0.05)


def test_instability_stops_with_partial_results(tmp_path):
    """A time step 1.5x the critical one (check_dt off) blows up: the run stops
    naming step, time and body and keeps the frames written so far."""
    k, m = 10.0, 1e-3
    dt = 1.5 * 2 / np.sqrt(k / m)
    with pytest.raises(SolverError) as ei:
        run_model(oscillator(k=k, m=m, duration=2.0, interval=dt), progress=False, dt=dt, check_dt=False,
                  out_dir=tmp_path)
    msg = str(ei.value)
    assert "step 'free'" in msg and "t = " in msg and "body 'ball'" in msg
    part = ei.value.results
    assert not part.complete and len(part.time) >= 1 and part.time[0] == 0.0
    back = read_results(tmp_path / "results.h5")
    assert not back.complete and back.message == msg


def test_bad_input_names_the_culprit():
    model = oscillator()
    model.springs[0].b = Endpoint("nobody", np.zeros(3))
    with pytest.raises(SolverError, match="spring 's'.*nobody"):
        run_model(model, progress=False)
    model = oscillator()
    model.bodies[1].mass = -1.0
    with pytest.raises(SolverError, match="rigid body 'ball'"):
        run_model(model, progress=False)
    model = oscillator()
    model.steps = []
    with pytest.raises(SolverError, match="no steps"):
        run_model(model, progress=False)


def test_pose_matrix_reference_is_identity():
    b = ball(com=(1.0, 2.0, 3.0))
    b.inertia = np.array([[2.0, 0.1, 0.0], [0.1, 3.0, 0.2], [0.0, 0.2, 4.0]])
    from kneeprep.solver.rigid import principal_frame
    w, Q = principal_frame(b.inertia)
    np.testing.assert_allclose(Q @ np.diag(w) @ Q.T, b.inertia, atol=1e-12)
    np.testing.assert_allclose(pose_matrix(b.com, Q, Q, b.com), np.eye(4), atol=1e-12)


def test_solve_deck_runs_a_native_deck(tmp_path):
    native = pytest.importorskip("kneeprep.formats.native")
    from kneeprep.solver.run import solve_deck
    model = oscillator(duration=0.05, interval=0.01)
    deck = tmp_path / "osc.kdeck"
    native.write_kdeck(model, deck)
    res = solve_deck(deck, tmp_path / "out", progress=False)
    direct = run_model(model, progress=False)
    np.testing.assert_allclose(res.body_poses, direct.body_poses, atol=1e-12)
    assert read_results(tmp_path / "out" / "results.h5").complete

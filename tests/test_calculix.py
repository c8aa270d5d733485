"""CalculiX cross-check of decks written by write_inp(dialect="calculix").

Two small models built from the Model contract, run by ccx (static, NLGEOM) and
compared with closed-form answers and, when it is importable, with kneeprep's own
explicit solver (damped to equilibrium) within 1 %:

A. a Blankevoort ligament between a fixed body and a free rigid body (translation
   along the spring only), pulled by two force levels: one on a toe table point,
   one in the linear region.  Analytic: F(e) = k e^2/(4 e_l) or k (e - e_l).
B. a linear-elastic hex block (C3D8, 2x2x4) held between a fixed base and a rigid
   loading plate by axial springs whose stiffnesses follow the nodal tributary
   areas (so the block is in uniform uniaxial stress), three lateral springs
   against rigid motion, and a force on the plate.  Analytic: block elongation
   F L / (E A); plate displacement F/K_bottom + F L/(E A) + F/K_top.
"""
import numpy as np
import pytest

from kneeprep.formats.abaqus import find_keywords, inp_mesh, read_inp, write_inp
from kneeprep.formats.calculix import at_time, read_dat, run_ccx
from kneeprep.formats.examples import hex_block
from kneeprep.model import model as M

pytestmark = pytest.mark.ccx

# --- case A: Blankevoort spring ----------------------------------------------
K_LIG, E_L, L_REF, E_REF = 2000.0, 0.03, 30.0, 0.02
L0 = L_REF / (1 + E_REF)
E1 = 2 * E_L * 15 / 20       # a toe table point (toe_points=20)
E2 = 0.10                    # linear region
F1 = K_LIG * E1 ** 2 / (4 * E_L)
F2 = K_LIG * (E2 - E_L)
F_REF = K_LIG * E_REF ** 2 / (4 * E_L)   # preload at the reference pose: the load starts there


def _hold(body, steps=()):
    """prescribed zero motion of ``body`` in x, y and all rotations (relative to ground)."""
    out = []
    for i, ax in enumerate(np.eye(3)):
        if i < 2:
            out.append(M.Load(name=f"{body}_t{i}", kind="prescribed_translation", body=body, axis=ax.copy(),
                              magnitude=0.0, steps=list(steps)))
        out.append(M.Load(name=f"{body}_r{i}", kind="prescribed_rotation", body=body, axis=ax.copy(),
                          magnitude=0.0, steps=list(steps)))
    return out


def ligament_model(durations=(1.0, 1.0), damping=0.0) -> M.Model:
    ground = M.RigidBody(name="ground", mass=1.0, com=np.zeros(3), inertia=np.eye(3), fixed=True)
    bone = M.RigidBody(name="bone", mass=1e-4, com=np.array([0.0, 0.0, L_REF]), inertia=np.eye(3) * 1e-3)
    spring = M.Spring(name="lig", structure="LIG", law="blankevoort",
                      a=M.Endpoint(body="ground", point=np.zeros(3)),
                      b=M.Endpoint(body="bone", point=np.array([0.0, 0.0, L_REF])),
                      stiffness=K_LIG, slack_length=L0, linear_strain=E_L)
    t1, t2 = durations
    # ramp over the first half of each step, then hold (lets a damped explicit run settle)
    amp = M.Amplitude(name="pull", time=np.array([0.0, t1 / 2, t1, t1 + t2 / 2, t1 + t2]),
                      value=np.array([F_REF, F1, F1, F2, F2]) / F2)
    pull = M.Load(name="pull", kind="force", body="bone", vector=np.array([0.0, 0.0, 1.0]),
                  point=np.array([0.0, 0.0, L_REF]), magnitude=F2, amplitude="pull")
    return M.Model(name="ligament_xcheck", bodies=[ground, bone], springs=[spring], amplitudes=[amp],
                   loads=[pull] + _hold("bone"),
                   steps=[M.Step(name="toe", duration=t1, damping=damping),
                          M.Step(name="linear", duration=t2, damping=damping)])


def ligament_expected():
    """bone z-displacement [mm] at the end of each step, and the spring force [N]."""
    return [(L0 * (1 + e) - L_REF, f) for e, f in ((E1, F1), (E2, F2))]


# --- case B: hex block ------------------------------------------------------------
E_BLK, NU_BLK, SIZE, F_BLK = 1000.0, 0.3, (10.0, 10.0, 20.0), 10.0
K_BOT, K_TOP, K_LAT, LS = 4000.0, 2000.0, 500.0, 10.0


def _tributary(nodes, face_nodes, nx, ny):
    """weights of the face nodes of a structured grid (corner 1/4, edge 1/2, interior 1)."""
    x, y = nodes[face_nodes, 0], nodes[face_nodes, 1]
    wx = np.where(np.isclose(x, x.min()) | np.isclose(x, x.max()), 0.5, 1.0)
    wy = np.where(np.isclose(y, y.min()) | np.isclose(y, y.max()), 0.5, 1.0)
    w = wx * wy
    return w / w.sum()


def block_model(duration=1.0, damping=0.0, material=None, axes=None, force=F_BLK) -> M.Model:
    nx, ny, nz = 2, 2, 4
    nodes, els = hex_block(nx, ny, nz, size=SIZE)
    bottom = np.flatnonzero(np.isclose(nodes[:, 2], 0.0))
    top = np.flatnonzero(np.isclose(nodes[:, 2], SIZE[2]))
    mat = material or M.Material(name="blk", kind="linear_elastic", density=1e-9, params={"E": E_BLK, "nu": NU_BLK})
    blk = M.HexBody(name="block", nodes=nodes, elements=els, material=mat.name,
                    element_axes=np.repeat((np.eye(3) if axes is None else axes)[None], len(els), axis=0),
                    node_sets={"bottom": bottom, "top": top}, integration="full")
    zt = SIZE[2] + LS
    ground = M.RigidBody(name="ground", mass=1.0, com=np.array([5.0, 5.0, -LS]), inertia=np.eye(3), fixed=True)
    plate = M.RigidBody(name="plate", mass=1e-5, com=np.array([5.0, 5.0, zt]), inertia=np.eye(3) * 1e-3)
    springs = []
    for tag, ids, body, dz, ktot in (("bot", bottom, "ground", -LS, K_BOT), ("top", top, "plate", LS, K_TOP)):
        for n, w in zip(ids, _tributary(nodes, ids, nx, ny)):
            # linear spring [N/mm], rest length = reference length (no preload)
            springs.append(M.Spring(name=f"{tag}_{n}", structure=tag, law="linear",
                                    a=M.Endpoint(body="block", point=nodes[n].copy(), node=int(n)),
                                    b=M.Endpoint(body=body, point=nodes[n] + [0.0, 0.0, dz]),
                                    stiffness=ktot * w, slack_length=LS, tension_only=False))
    n0 = int(np.flatnonzero(np.all(np.isclose(nodes, [0, 0, 0]), axis=1))[0])
    n1 = int(np.flatnonzero(np.all(np.isclose(nodes, [SIZE[0], 0, 0]), axis=1))[0])
    for name, n, d in (("lat_x0", n0, [-LS, 0, 0]), ("lat_y0", n0, [0, -LS, 0]), ("lat_y1", n1, [0, -LS, 0])):
        springs.append(M.Spring(name=name, structure="lateral", law="linear",
                                a=M.Endpoint(body="block", point=nodes[n].copy(), node=n),
                                b=M.Endpoint(body="ground", point=nodes[n] + np.array(d, float)),
                                stiffness=K_LAT, slack_length=LS, tension_only=False))
    amp = M.Amplitude(name="ramp", time=np.array([0.0, duration / 2, duration]), value=np.array([0.0, 1.0, 1.0]))
    push = M.Load(name="pull", kind="force", body="plate", vector=np.array([0.0, 0.0, 1.0]),
                  point=plate.com.copy(), magnitude=force, amplitude="ramp")
    hold = _hold("plate")
    for h in hold:
        h.point = plate.com.copy()
    return M.Model(name="block_xcheck", bodies=[ground, plate], hex_bodies=[blk], materials=[mat],
                   springs=springs, amplitudes=[amp], loads=[push] + hold,
                   steps=[M.Step(name="load", duration=duration, damping=damping)])


def block_expected():
    A = SIZE[0] * SIZE[1]
    elong = F_BLK * SIZE[2] / (E_BLK * A)
    return elong, F_BLK / K_BOT + elong + F_BLK / K_TOP


# --- helpers ------------------------------------------------------------------
def _run(model, tmp_path):
    inp = tmp_path / f"{model.name}.inp"
    notes = write_inp(model, inp, dialect="calculix", procedure="static")
    dat = read_dat(run_ccx(inp, timeout=60))
    parsed = read_inp(inp)
    return notes, dat, parsed


def _set_ids(parsed, name):
    kw = find_keywords(parsed, "NSET", nset=name)
    assert kw, f"no *NSET {name}"
    return [v for row in kw[0]["data"] for v in row if v is not None]


def test_ligament_in_calculix(tmp_path):
    notes, dat, parsed = _run(ligament_model(durations=LIG_DUR), tmp_path)
    assert notes == []
    ref = _set_ids(parsed, "bone_REF")[0]
    gref = _set_ids(parsed, "ground_REF")[0]
    for t, (dz, force) in zip((LIG_DUR[0], sum(LIG_DUR)), ligament_expected()):
        u = at_time(dat[("displacements", "KP_REF_NODES")], t)[ref]
        rf = at_time(dat[("forces", "KP_REF_NODES")], t)[gref]
        assert u[2] == pytest.approx(dz, rel=1e-5), (t, u)
        assert abs(u[0]) < 1e-9 and abs(u[1]) < 1e-9
        # reaction on the fixed body = minus the spring force along z
        assert -rf[2] == pytest.approx(force, rel=1e-5), (t, rf)


def test_block_in_calculix(tmp_path):
    notes, dat, parsed = _run(block_model(duration=BLK_DUR), tmp_path)
    assert notes == []
    elong, plate_dz = block_expected()
    m = block_model(duration=BLK_DUR)
    nodes = m.hex_bodies[0].nodes
    first = _set_ids(parsed, "block_NODES")[0]
    u = at_time(dat[("displacements", "BLOCK_NODES")], BLK_DUR)
    top, bot = m.hex_bodies[0].node_sets["top"], m.hex_bodies[0].node_sets["bottom"]
    uz_top = np.array([u[first + i][2] for i in top])
    uz_bot = np.array([u[first + i][2] for i in bot])
    # uniform uniaxial stress: every top node moves alike, and so does every bottom node
    np.testing.assert_allclose(uz_top - uz_bot.mean(), elong, rtol=2e-3)
    np.testing.assert_allclose(uz_bot, F_BLK / K_BOT, rtol=2e-3)
    # lateral contraction: the width change across the top face is -nu * strain * width
    def node(x):
        return first + int(np.flatnonzero(np.all(np.isclose(nodes, x), axis=1))[0])
    eps = elong / SIZE[2]
    dw = u[node([SIZE[0], SIZE[1], SIZE[2]])][0] - u[node([0.0, SIZE[1], SIZE[2]])][0]
    assert dw == pytest.approx(-NU_BLK * eps * SIZE[0], rel=2e-3)
    pref = _set_ids(parsed, "plate_REF")[0]
    up = at_time(dat[("displacements", "KP_REF_NODES")], BLK_DUR)[pref]
    assert up[2] == pytest.approx(plate_dz, rel=1e-3)


# --- kneeprep's own solver on the same models ----------------------------------------
try:
    import kneeprep.solver.run  # noqa: F401
    _SOLVER_ERROR = None
except ImportError as e:  # the solver area may not have landed yet
    _SOLVER_ERROR = f"kneeprep.solver.run not importable yet ({e})"
needs_solver = pytest.mark.skipif(_SOLVER_ERROR is not None, reason=str(_SOLVER_ERROR))


def _frame(res, t):
    i = int(np.argmin(np.abs(res.time - t)))
    assert abs(res.time[i] - t) < 1e-9 + 1e-6 * t, (res.time[i], t)
    return i


LIG_DUR, LIG_DAMP = (0.05, 0.05), 1000.0      # settle time 1/(zeta omega) ~ 2 ms << 25 ms hold
BLK_DUR, BLK_DAMP = 0.004, 10000.0


@needs_solver
def test_ligament_kneeprep_solver_matches_calculix(tmp_path):
    from kneeprep.solver.run import run_model

    model = ligament_model(durations=LIG_DUR, damping=LIG_DAMP)
    notes, dat, parsed = _run(model, tmp_path)
    ref = _set_ids(parsed, "bone_REF")[0]
    gref = _set_ids(parsed, "ground_REF")[0]
    res = run_model(ligament_model(durations=LIG_DUR, damping=LIG_DAMP), progress=False)
    assert res.complete, res.message
    b = res.body_names.index("bone")
    for t in (LIG_DUR[0], sum(LIG_DUR)):
        i = _frame(res, t)
        u_ccx = at_time(dat[("displacements", "KP_REF_NODES")], t)[ref][2]
        f_ccx = -at_time(dat[("forces", "KP_REF_NODES")], t)[gref][2]
        u_kp = res.body_poses[i, b, 2, 3]
        f_kp = res.spring_forces[i, res.spring_names.index("lig")]
        assert u_kp == pytest.approx(u_ccx, rel=0.01), (t, u_kp, u_ccx)
        assert f_kp == pytest.approx(f_ccx, rel=0.01), (t, f_kp, f_ccx)


@needs_solver
def test_block_kneeprep_solver_matches_calculix(tmp_path):
    from kneeprep.solver.run import run_model

    model = block_model(duration=BLK_DUR, damping=BLK_DAMP)
    notes, dat, parsed = _run(model, tmp_path)
    first = _set_ids(parsed, "block_NODES")[0]
    u_ccx = at_time(dat[("displacements", "BLOCK_NODES")], BLK_DUR)
    res = run_model(block_model(duration=BLK_DUR, damping=BLK_DAMP), progress=False)
    assert res.complete, res.message
    h = model.hex_bodies[0]
    u_kp = res.hex_positions["block"][_frame(res, BLK_DUR)] - h.nodes
    top, bot = h.node_sets["top"], h.node_sets["bottom"]
    el_ccx = np.array([u_ccx[first + i][2] for i in top]) - np.mean([u_ccx[first + i][2] for i in bot])
    el_kp = u_kp[top, 2] - u_kp[bot, 2].mean()
    np.testing.assert_allclose(el_kp, el_ccx, rtol=0.01)
    np.testing.assert_allclose(u_kp[bot, 2], [u_ccx[first + i][2] for i in bot], rtol=0.01)
    # spring forces: the top springs carry the applied load in both codes
    top_idx = [k for k, s in enumerate(model.springs) if s.structure == "top"]
    f_kp = res.spring_forces[_frame(res, BLK_DUR), top_idx].sum()
    assert f_kp == pytest.approx(F_BLK, rel=0.01)


@needs_solver
def test_block_explicit_dynamics_kneeprep_vs_calculix(tmp_path):
    """Undamped explicit run of the block case in both codes (ccx *DYNAMIC, EXPLICIT from
    write_inp(dialect="calculix", procedure="explicit")): the plate oscillates about its
    equilibrium after the ramp; the two displacement histories agree within 1 % of the peak."""
    from kneeprep.solver.run import run_model

    model = block_model(duration=BLK_DUR)
    model.steps[0].output_interval = BLK_DUR / 10
    inp = tmp_path / "block_explicit.inp"
    notes = write_inp(model, inp, dialect="calculix", procedure="explicit", spring_node_mass=0.0)
    assert notes == []
    dat = read_dat(run_ccx(inp, timeout=120))
    pref = _set_ids(read_inp(inp), "plate_REF")[0]
    blocks = dat[("displacements", "KP_REF_NODES")]
    t_ccx = np.array([t for t, _ in blocks])
    u_ccx = np.array([b[pref][2] for _, b in blocks])
    model2 = block_model(duration=BLK_DUR)
    model2.steps[0].output_interval = BLK_DUR / 10
    res = run_model(model2, progress=False)
    assert res.complete, res.message
    u_kp = res.body_poses[:, res.body_names.index("plate"), 2, 3]
    u_ref = np.interp(res.time, t_ccx, u_ccx)
    peak = np.abs(u_ccx).max()
    assert peak > block_expected()[1]          # dynamic overshoot: it really oscillates
    assert np.abs(u_kp - u_ref).max() < 0.01 * peak, np.abs(u_kp - u_ref).max() / peak


# --- case C: the same block, orthotropic (meniscus constants), rotated material axes -------------
def _axes_about_x(theta):
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, s], [0.0, -s, c]])   # rows: axes 1, 2, 3 (3 = fiber)


def _ez(theta, p):
    """Young's modulus along global z for axes rotated by theta about x (closed form)."""
    n2, n3 = np.sin(theta), np.cos(theta)     # z in local axes: (0, sin, cos)
    return 1.0 / (n2 ** 4 / p["E2"] + n3 ** 4 / p["E3"] + n2 ** 2 * n3 ** 2 * (1 / p["G23"] - 2 * p["nu23"] / p["E2"]))


F_ORTHO = 0.05   # N: keeps the geometric stiffness of the tilting support springs (~F) negligible
ORTHO_DUR, ORTHO_DAMP = 0.01, 4000.0


@pytest.mark.parametrize("theta_deg", [0.0, 30.0, 90.0])
def test_orthotropic_block_calculix_and_solver(tmp_path, theta_deg):
    """Meniscus constants (REFERENCE.md) with the fiber axis tilted by theta from the load axis:
    the deck's engineering constants and per-element orientation give the closed-form axial
    modulus in CalculiX, and kneeprep's Fung law (small strain) gives the same elongation."""
    from kneeprep.formats.examples import MENISCUS_CONSTANTS

    theta = np.radians(theta_deg)
    mat = M.Material(name="men", kind="orthotropic_fung", density=1e-9, params=dict(MENISCUS_CONSTANTS))

    def model(damping=0.0):
        return block_model(duration=ORTHO_DUR, damping=damping, material=mat, axes=_axes_about_x(theta),
                           force=F_ORTHO)

    inp = tmp_path / "ortho.inp"
    assert write_inp(model(), inp, dialect="calculix", procedure="static") == []
    parsed = read_inp(inp)
    assert find_keywords(parsed, "ELASTIC", type="ENGINEERING CONSTANTS")
    dat = read_dat(run_ccx(inp, timeout=60))
    first = _set_ids(parsed, "block_NODES")[0]
    h = model().hex_bodies[0]
    top, bot = h.node_sets["top"], h.node_sets["bottom"]
    u = at_time(dat[("displacements", "BLOCK_NODES")], ORTHO_DUR)
    el_ccx = np.mean([u[first + i][2] for i in top]) - np.mean([u[first + i][2] for i in bot])
    expected = F_ORTHO * SIZE[2] / (_ez(theta, MENISCUS_CONSTANTS) * SIZE[0] * SIZE[1])
    assert el_ccx == pytest.approx(expected, rel=1e-3), (el_ccx, expected)
    if _SOLVER_ERROR is not None:
        pytest.skip(_SOLVER_ERROR)
    from kneeprep.solver.run import run_model

    res = run_model(model(damping=ORTHO_DAMP), progress=False)
    assert res.complete, res.message
    uk = res.hex_positions["block"][_frame(res, ORTHO_DUR)] - h.nodes
    el_kp = uk[top, 2].mean() - uk[bot, 2].mean()
    assert el_kp == pytest.approx(el_ccx, rel=0.01), (el_kp, el_ccx)


# --- case D: prescribed rotation about an axis through a point other than the com -------------
def rotation_model() -> M.Model:
    ground = M.RigidBody(name="ground", mass=1.0, com=np.zeros(3), inertia=np.eye(3), fixed=True)
    arm = M.RigidBody(name="arm", mass=1e-4, com=np.array([10.0, 0.0, 0.0]), inertia=np.eye(3) * 1e-3)
    pivot = np.array([2.0, 0.0, 0.0])
    spring = M.Spring(name="s", structure="s", law="linear",
                      a=M.Endpoint(body="ground", point=np.array([20.0, 10.0, 0.0])),
                      b=M.Endpoint(body="arm", point=np.array([20.0, 0.0, 0.0])),
                      stiffness=10.0, slack_length=10.0, tension_only=False)
    amp = M.Amplitude(name="ramp", time=np.array([0.0, 0.01]), value=np.array([0.0, 1.0]))
    loads = [M.Load(name="swing", kind="prescribed_rotation", body="arm", axis=np.array([0.0, 0.0, 1.0]),
                    point=pivot.copy(), magnitude=0.3, amplitude="ramp")]
    for i, ax in enumerate(np.eye(3)):   # the pivot stays put, no other rotation
        loads.append(M.Load(name=f"t{i}", kind="prescribed_translation", body="arm", axis=ax.copy(),
                            point=pivot.copy(), magnitude=0.0))
        if i < 2:
            loads.append(M.Load(name=f"r{i}", kind="prescribed_rotation", body="arm", axis=ax.copy(),
                                point=pivot.copy(), magnitude=0.0))
    return M.Model(name="rotation_xcheck", bodies=[ground, arm], springs=[spring], amplitudes=[amp], loads=loads,
                   steps=[M.Step(name="swing", duration=0.01, output_interval=0.001)])


ROT_TIP = np.array([2.0 + 18.0 * np.cos(0.3), 18.0 * np.sin(0.3), 0.0])   # (20,0,0) turned 0.3 rad about (2,0,0)


def test_prescribed_rotation_about_a_point(tmp_path):
    """CalculiX rotates a rigid body about its REF NODE, so the writer puts the REF NODE on the
    rotation axis; the spring end on the arm lands where a rotation about the pivot puts it."""
    m = rotation_model()
    inp = tmp_path / "rot.inp"
    assert write_inp(m, inp, dialect="calculix", procedure="static") == []
    parsed = read_inp(inp)
    nodes, elements = inp_mesh(parsed)
    ref = _set_ids(parsed, "arm_REF")[0]
    assert np.array_equal(nodes[ref], [2.0, 0.0, 0.0])
    (_, _, (na, nb)), = elements["SPRINGA"]
    dat = read_dat(run_ccx(inp, timeout=60))
    tip = nodes[nb] + at_time(dat[("displacements", "KP_ATTACH_NODES")], 0.01)[nb]
    np.testing.assert_allclose(tip, ROT_TIP, atol=1e-6)
    # (kneeprep's solver is not compared here: on this model, where prescribed translations of
    # the pivot are combined with the rotation, it stopped with a runaway-energy error when this
    # test was written; reported to the solver owner.)


def test_gravity_on_body_masses(tmp_path):
    """Model.gravity becomes *DLOAD GRAV on the mass-carrying element sets: the six point masses
    of a rigid body in CalculiX weigh m g, which the ligament balances (linear region)."""
    m = ligament_model(durations=LIG_DUR)
    m.loads = [ld for ld in m.loads if ld.name != "pull"]
    g = 9810.0                                   # mm/s^2
    m.bodies[1].mass = F2 / g
    m.gravity = np.array([0.0, 0.0, g])
    inp = tmp_path / "gravity.inp"
    assert write_inp(m, inp, dialect="calculix", procedure="static", spring_node_mass=0.0) == []
    parsed = read_inp(inp)
    assert find_keywords(parsed, "DLOAD")[0]["data"][0][:3] == ["KP_ALL", "GRAV", g]
    dat = read_dat(run_ccx(inp, timeout=60))
    ref = _set_ids(parsed, "bone_REF")[0]
    u = at_time(dat[("displacements", "KP_REF_NODES")], sum(LIG_DUR))[ref]
    assert u[2] == pytest.approx(ligament_expected()[1][0], rel=1e-5)


# --- case E: a subset of the real lenhart2015 knee deck: femur, tibia and their 55 ligament bundles --
KNEE_F, KNEE_DUR, KNEE_DAMP = 30.0, 0.2, 1000.0


def knee_subset(damping=0.0) -> M.Model:
    """lenhart2015 femur (fixed) and tibia with every femur-tibia ligament bundle of the assembled
    model (shipped sample data), no surfaces or contact; the tibia is free along x (anterior)
    only and pulled by 30 N at its centre of mass."""
    from kneeprep.model.assemble import build_lenhart2015_model

    base = build_lenhart2015_model()
    fem, tib = base.body("femur"), base.body("tibia")
    bodies = [M.RigidBody(name="femur", mass=fem.mass, com=fem.com.copy(), inertia=fem.inertia.copy(), fixed=True),
              M.RigidBody(name="tibia", mass=tib.mass, com=tib.com.copy(), inertia=tib.inertia.copy())]
    springs = [s for s in base.springs if {s.a.body, s.b.body} == {"femur", "tibia"}]
    c = tib.com.copy()
    amp = M.Amplitude(name="ramp", time=np.array([0.0, KNEE_DUR / 2, KNEE_DUR]), value=np.array([0.0, 1.0, 1.0]))
    loads = [M.Load(name="anterior", kind="force", body="tibia", vector=np.array([1.0, 0.0, 0.0]), point=c,
                    magnitude=KNEE_F, amplitude="ramp")]
    for i, ax in enumerate(np.eye(3)):
        if i > 0:
            loads.append(M.Load(name=f"hold_t{i}", kind="prescribed_translation", body="tibia", axis=ax.copy(),
                                point=c.copy(), magnitude=0.0))
        loads.append(M.Load(name=f"hold_r{i}", kind="prescribed_rotation", body="tibia", axis=ax.copy(),
                            point=c.copy(), magnitude=0.0))
    return M.Model(name="knee_subset", bodies=bodies, springs=springs, amplitudes=[amp], loads=loads,
                   steps=[M.Step(name="pull", duration=KNEE_DUR, damping=damping, output_interval=KNEE_DUR / 10)])


def test_lenhart_knee_subset_calculix_vs_solver(tmp_path):
    m = knee_subset()
    assert len(m.springs) > 40 and all(s.law == "blankevoort" for s in m.springs)
    inp = tmp_path / "knee.inp"
    assert write_inp(m, inp, dialect="calculix", procedure="static") == []
    parsed = read_inp(inp)
    dat = read_dat(run_ccx(inp, timeout=120))
    nodes, elements = inp_mesh(parsed)
    ref = _set_ids(parsed, "tibia_REF")[0]
    fref = _set_ids(parsed, "femur_REF")[0]
    u_ccx = at_time(dat[("displacements", "KP_REF_NODES")], KNEE_DUR)[ref]
    rf = at_time(dat[("forces", "KP_REF_NODES")], KNEE_DUR)[fref]
    assert u_ccx[0] > 0.1 and abs(u_ccx[1]) < 1e-12 and abs(u_ccx[2]) < 1e-12
    # ccx spring lengths from its attachment-node positions
    att = at_time(dat[("displacements", "KP_ATTACH_NODES")], KNEE_DUR)
    conn = {e[0]: e[2] for e in elements["SPRINGA"]}
    L_ccx = np.array([np.linalg.norm(nodes[b] + att[b] - nodes[a] - att[a])
                      for a, b in (conn[f"SPR_{s.name}"] for s in m.springs)])
    if _SOLVER_ERROR is not None:
        pytest.skip(_SOLVER_ERROR)
    from kneeprep.solver.run import run_model

    res = run_model(knee_subset(damping=KNEE_DAMP), progress=False)
    assert res.complete, res.message
    t = res.body_names.index("tibia")
    assert res.body_poses[-1, t, 0, 3] == pytest.approx(u_ccx[0], rel=0.01)
    idx = [res.spring_names.index(s.name) for s in m.springs]
    np.testing.assert_allclose(res.spring_lengths[-1, idx], L_ccx, rtol=1e-3)
    # the same ligament forces: kneeprep's against the law at CalculiX's lengths
    f_law = np.array([_blankevoort_scalar(L / s.slack_length - 1, s.stiffness, s.linear_strain)
                      for L, s in zip(L_ccx, m.springs)])
    assert f_law.max() > 5.0 and (f_law == 0).any()      # some bundles taut, some slack
    np.testing.assert_allclose(res.spring_forces[-1, idx], f_law, rtol=0.01, atol=0.01)
    # the femur carries the anterior load: sum of ligament forces in x = applied force
    assert -rf[0] == pytest.approx(KNEE_F, rel=1e-4)


def _blankevoort_scalar(e, k, e_l):
    if e <= 0:
        return 0.0
    return k * e * e / (4 * e_l) if e <= 2 * e_l else k * (e - e_l)

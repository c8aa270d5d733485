"""Kinematics/forces tables from hand-made Model + Results, CSV round trip and validation, .sto trials."""
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation as Rot

from kneeprep.errors import KneeprepError
from kneeprep.model.model import ContactPair, Endpoint, HexBody, Load, Model, RigidBody, Spring, TriSurface
from kneeprep.model.results import Results
from kneeprep.post import tables
from kneeprep.post.kinematics import PF_COLUMNS, TF_COLUMNS, compose_grood_suntay

DATA = Path(__file__).parent / "data" / "post"


def _frame(R, o):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, o
    return T


def make_case(side="right", n=31, flex_max=90.0, acl=True, seed=0, anterior_per_deg=-0.02, flex=None, anterior=None,
              ant_load=None, ie_load=None):
    """A synthetic knee: femur fixed, tibia and patella moved by prescribed Grood-Suntay coordinates.

    The model frame is deliberately not aligned with the anatomy (femoral frame rotated), and the tibial
    anatomical frame is not the identity, so frame composition is exercised. Returns (model, results,
    truth) with truth = the GS coordinates used."""
    Rf = Rot.from_rotvec([0.2, -0.3, 0.1]).as_matrix()
    A_fem = _frame(Rf, [5.0, -3.0, 2.0])
    # tibial anatomical frame at the reference pose: 2 deg flexion, 1 mm anterior of the femoral frame
    A_tib = compose_grood_suntay(A_fem, 2.0, 1.0, -3.0, 0.5, 1.0, -2.0, side)[0]
    A_pat = compose_grood_suntay(A_fem, 5.0, 0.0, 2.0, 3.0, 35.0, 20.0, side)[0]
    flex = np.linspace(0.0, flex_max, n) if flex is None else np.asarray(flex, float)
    n = len(flex)
    truth = {"tf_flexion_deg": flex, "tf_valgus_deg": 1.0 + 0.02 * flex, "tf_external_deg": -3.0 + 0.15 * flex,
             "tf_lateral_mm": 0.5 + 0.01 * flex,
             "tf_anterior_mm": 1.0 + anterior_per_deg * flex if anterior is None else np.asarray(anterior, float),
             "tf_superior_mm": -2.0 - 0.01 * flex,
             "pf_flexion_deg": 0.7 * flex + 5.0, "pf_lateral_spin_deg": 0.05 * flex, "pf_lateral_tilt_deg": 2.0 + 0.03 * flex,
             "pf_lateral_mm": 3.0 + 0.02 * flex, "pf_anterior_mm": 35.0 - 0.1 * flex, "pf_superior_mm": 20.0 - 0.3 * flex}
    G_tib = compose_grood_suntay(A_fem, *(truth[k] for k in TF_COLUMNS), side)
    G_pat = compose_grood_suntay(A_fem, *(truth[k] for k in PF_COLUMNS), side)
    P_tib = G_tib @ np.linalg.inv(A_tib)               # reference -> current
    P_pat = G_pat @ np.linalg.inv(A_pat)
    lat = A_tib[:3, 2] if side == "right" else -A_tib[:3, 2]
    up, ant = A_tib[:3, 1], A_tib[:3, 0]
    o_t = A_tib[:3, 3]
    # tibial cartilage plates (ellipses, 40 x 30 mm) 22 mm medial and lateral of the tibial origin
    ang = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    surfs = {}
    for nm, sgn in (("medial_tibial_cartilage", -1.0), ("lateral_tibial_cartilage", 1.0)):
        ring = o_t + np.outer(sgn * 22 + 15 * np.cos(ang), lat) + np.outer(20 * np.sin(ang) - 3, ant)
        verts = np.vstack([ring.mean(axis=0), ring])
        faces = np.array([[0, 1 + i, 1 + (i + 1) % 24] for i in range(24)])
        surfs[nm] = TriSurface(verts, faces)
    bodies = [RigidBody("femur", 1e-3, A_fem[:3, 3], np.eye(3), anatomical_frame=A_fem, fixed=True),
              RigidBody("tibia", 1e-3, o_t, np.eye(3), surfaces=surfs, anatomical_frame=A_tib),
              RigidBody("patella", 1e-4, A_pat[:3, 3], np.eye(3), anatomical_frame=A_pat)]
    E = lambda b, p: Endpoint(b, np.asarray(p, float))  # noqa: E731
    springs = []
    if acl:
        springs += [Spring("ACLam_1", "ACLam", "blankevoort", E("tibia", o_t + 5 * ant), E("femur", o_t + 30 * up), 5000.0, 30.0),
                    Spring("ACLpl_1", "ACLpl", "blankevoort", E("tibia", o_t + 3 * ant), E("femur", o_t + 28 * up), 4000.0, 28.0)]
    springs += [Spring("MCL_1", "MCL", "blankevoort", E("tibia", o_t - 40 * lat - 20 * up), E("femur", o_t - 40 * lat + 30 * up), 2000.0, 50.0),
                Spring("MCL_2", "MCL", "blankevoort", E("tibia", o_t - 40 * lat - 25 * up), E("femur", o_t - 40 * lat + 30 * up), 2000.0, 55.0),
                Spring("PT_1", "patellar_tendon", "blankevoort", E("patella", A_pat[:3, 3] - 20 * up), E("tibia", o_t + 30 * ant - 30 * up), 9000.0, 50.0),
                Spring("horn_1", "medial_meniscus_horns", "linear", Endpoint("medial_meniscus", o_t + 1.0, 0), E("tibia", o_t), 100.0, 1.0)]
    hexb = HexBody("medial_meniscus", np.array([o_t + 1.0]), np.zeros((0, 8), int), "men", np.zeros((0, 3, 3)))
    contacts = [ContactPair("tf_med", ("femur", "femoral_cartilage"), ("tibia", "medial_tibial_cartilage")),
                ContactPair("tf_lat", ("tibia", "lateral_tibial_cartilage"), ("femur", "femoral_cartilage")),
                ContactPair("fem_menisc", ("femur", "femoral_cartilage"), ("medial_meniscus", "top")),
                ContactPair("pf", ("femur", "femoral_cartilage"), ("patella", "patellar_cartilage"))]
    loads = [Load("ant_drawer", "force", "tibia", vector=ant.copy(), frame="tibia", point=o_t - 300 * up),
             Load("ie_torque", "torque", "tibia", vector=up.copy(), frame="tibia"),
             Load("quadriceps", "actuator", "patella", point=A_pat[:3, 3] + 20 * up, relative_to="femur",
                  point_b=A_fem[:3, 3] + 200 * up)]
    model = Model("synthetic", bodies=bodies, hex_bodies=[hexb], springs=springs, contacts=contacts, loads=loads,
                  meta={"side": side, "condition": "intact" if acl else "acl_deficient",
                        "case_kind": "laxity" if ant_load is not None else "passive_flexion"})
    t = np.linspace(0, 1.0, n)
    poses = np.tile(np.eye(4), (n, 3, 1, 1))
    poses[:, 1], poses[:, 2] = P_tib, P_pat
    sforce = np.c_[[np.maximum(0, 100 * np.sin(np.radians(flex) + k)) for k in range(len(springs))]].T
    # contact: forces on the slave in the model frame; CoPs on the plateau (medial/lateral of the tibial origin)
    Rt = G_tib[:, :3, :3]
    lat_g = np.einsum("nij,j->ni", Rt, (lat @ A_tib[:3, :3]))          # current lateral direction
    up_g, ant_g = Rt[:, :, 1], Rt[:, :, 0]
    ot = G_tib[:, :3, 3]
    fmed, flat_, fmen, fpf = 300 + 2 * flex, 200 + flex, 50 + 0 * flex, 100 + 5 * flex
    cf = np.zeros((n, 4, 3))
    cf[:, 0] = -fmed[:, None] * up_g                    # femur pushes the (slave) tibia distally
    cf[:, 1] = +flat_[:, None] * up_g                   # slave is the femur: tibia pushes it proximally
    cf[:, 2] = -fmen[:, None] * up_g
    cf[:, 3] = -fpf[:, None] * G_pat[:, :3, 0]
    cop = np.zeros((n, 4, 3))
    cop[:, 0] = ot - 20 * lat_g + (2 - 0.1 * flex)[:, None] * ant_g     # posterior roll-back with flexion
    cop[:, 1] = ot + 22 * lat_g + (-1 - 0.12 * flex)[:, None] * ant_g
    cop[:, 2] = ot - 30 * lat_g - 5 * ant_g
    cop[:, 3] = G_pat[:, :3, 3] + 4 * np.einsum("nij,j->ni", G_pat[:, :3, :3], [0, 0, 1.0 if side == "right" else -1.0])
    cop[:3, 3] = np.nan                                 # no PF contact in the first frames
    cf[:3, 3] = 0.0
    load_vals = np.c_[80 * np.sin(2 * np.pi * t) if ant_load is None else ant_load, 8000 * np.cos(2 * np.pi * t) if ie_load is None else ie_load,
                      np.full(n, np.nan)]
    act = np.c_[np.full(n, np.nan), np.full(n, np.nan), 200 + 10 * flex]
    res = Results(time=t, step=np.zeros(n, int), step_names=["flex"], body_names=["femur", "tibia", "patella"],
                  body_poses=poses, spring_names=[s.name for s in springs], spring_structures=[s.structure for s in springs],
                  spring_forces=sforce, spring_lengths=np.ones_like(sforce), contact_names=[c.name for c in contacts],
                  contact_force=cf, contact_area=np.ones((n, 4)), contact_cop=cop, load_names=[ld.name for ld in loads],
                  load_values=load_vals, actuator_forces=act,
                  hex_positions={"medial_meniscus": np.broadcast_to(o_t + 1.0, (n, 1, 3)).copy()})
    truth.update(fmed=fmed + fmen, flat=flat_, fpf=fpf, sforce=sforce, load_vals=load_vals, act=act)
    return model, res, truth


@pytest.mark.parametrize("side", ["right", "left"])
def test_kinematics_table_recovers_prescribed_motion(side):
    model, res, truth = make_case(side)
    tab = tables.kinematics_table(model, res, side)
    assert list(tab)[:13] == list(tables.KINEMATICS_COLUMNS + PF_COLUMNS)
    for k in TF_COLUMNS + PF_COLUMNS:
        np.testing.assert_allclose(tab[k], truth[k], atol=1e-9, err_msg=k)
    np.testing.assert_allclose(tab["quadriceps_N"], truth["act"][:, 2])
    np.testing.assert_allclose(tab["MCL_N"], truth["sforce"][:, 2] + truth["sforce"][:, 3])
    np.testing.assert_allclose(tab["ACLam_N"], truth["sforce"][:, 0])
    np.testing.assert_allclose(tab["tf_medial_contact_N"], truth["fmed"], rtol=1e-12)
    np.testing.assert_allclose(tab["tf_lateral_contact_N"], truth["flat"], rtol=1e-12)
    np.testing.assert_allclose(tab["pf_contact_N"], truth["fpf"] * (np.arange(len(res.time)) >= 3), rtol=1e-12)
    # applied loads: the anterior force is along the tibial anterior axis, the torque along its long axis:
    # +up is internal rotation for a right knee (external negative) and external for a left knee
    np.testing.assert_allclose(tab["applied_anterior_N"], truth["load_vals"][:, 0], atol=1e-9)
    np.testing.assert_allclose(tab["applied_lateral_N"], 0.0, atol=1e-9)
    sgn = -1.0 if side == "right" else 1.0
    np.testing.assert_allclose(tab["applied_external_Nm"], sgn * truth["load_vals"][:, 1] / 1000, atol=1e-9)
    # model.meta side is used when side is None
    tab2 = tables.kinematics_table(model, res)
    np.testing.assert_array_equal(tab2["tf_valgus_deg"], tab["tf_valgus_deg"])


def test_forces_table_contact_cop_and_ligament_split():
    model, res, truth = make_case("left")
    f = tables.forces_table(model, res)
    # medial CoP: force-weighted over the tibial pair (20 mm medial, 2 mm anterior) and the meniscus pair
    w1, w2 = 300 + 2 * truth["tf_flexion_deg"], 50.0
    np.testing.assert_allclose(f["tf_medial_cop_lateral_mm"], (w1 * -20 + w2 * -30) / (w1 + w2), atol=1e-9)
    fl = truth["tf_flexion_deg"]
    np.testing.assert_allclose(f["tf_medial_cop_anterior_mm"], (w1 * (2 - 0.1 * fl) + w2 * -5) / (w1 + w2), atol=1e-9)
    np.testing.assert_allclose(f["tf_lateral_cop_lateral_mm"], 22.0, atol=1e-9)
    np.testing.assert_allclose(f["tf_medial_contact_superior_N"], truth["fmed"], atol=1e-9)
    np.testing.assert_allclose(f["tf_lateral_contact_superior_N"], truth["flat"], atol=1e-9)
    assert np.isnan(f["pf_cop_lateral_mm"][:3]).all()
    np.testing.assert_allclose(f["pf_cop_lateral_mm"][3:], 4.0, atol=1e-9)
    # ligament vector sum: recompute by hand for frame 10 from the end points
    i = 10
    P = res.body_poses[i]
    tot = np.zeros(3)
    for j, s in enumerate(model.springs):
        if s.structure not in ("ACLam", "ACLpl", "MCL"):
            continue
        pa = P[1, :3, :3] @ s.a.point + P[1, :3, 3]
        pb = s.b.point
        tot += res.spring_forces[i, j] * (pb - pa) / np.linalg.norm(pb - pa)
    Tt = res.body_poses[i, 1] @ model.body("tibia").anatomical_frame
    loc = Tt[:3, :3].T @ tot
    assert f["lig_total_N"][i] == pytest.approx(np.linalg.norm(tot), rel=1e-12)
    assert f["lig_tensile_N"][i] == pytest.approx(loc[1], rel=1e-12)
    assert f["lig_shear_N"][i] == pytest.approx(np.hypot(loc[0], loc[2]), rel=1e-12)
    assert f["lig_lateral_N"][i] == pytest.approx(-loc[2], rel=1e-12)   # left knee: z points medial
    assert f["lig_tensile_N"][i] > 0                                     # ligaments pull the tibia proximally


def test_csv_round_trip_and_validation(tmp_path):
    model, res, truth = make_case("right", n=7)
    tab = tables.kinematics_table(model, res)
    p = tables.write_csv(tmp_path / "k.csv", tab, meta={"side": "right", "translation": "floating"})
    back, meta = tables.read_csv(p, return_meta=True)
    assert meta == {"side": "right", "translation": "floating"}
    assert list(back) == list(tab)
    for k in tab:
        np.testing.assert_array_equal(back[k], tab[k])            # repr() round-trips floats exactly
    text = p.read_text()
    # missing column
    (tmp_path / "m.csv").write_text(text.replace("tf_valgus_deg", "tf_varus_deg"))
    with pytest.raises(KneeprepError, match=r"m\.csv: missing column\(s\) \['tf_valgus_deg'\]"):
        tables.read_csv(tmp_path / "m.csv")
    # NaN frame
    lines = text.splitlines()
    row = lines[4].split(",")
    row[2] = "nan"
    (tmp_path / "n.csv").write_text("\n".join(lines[:4] + [",".join(row)] + lines[5:]) + "\n")
    with pytest.raises(KneeprepError, match=r"'tf_valgus_deg' is NaN/inf in 1 frame\(s\), data rows \[2\]"):
        tables.read_csv(tmp_path / "n.csv")
    assert np.isnan(tables.read_csv(tmp_path / "n.csv", allow_nan=True)["tf_valgus_deg"][1])
    # unit suffix
    (tmp_path / "u.csv").write_text(text.replace("quadriceps_N", "quadriceps"))
    with pytest.raises(KneeprepError, match="'quadriceps': name must end with a unit suffix"):
        tables.read_csv(tmp_path / "u.csv")
    # non-numeric, ragged, time order
    (tmp_path / "x.csv").write_text(text.replace(lines[3].split(",")[1], "abc", 1))
    with pytest.raises(KneeprepError, match="is not a number"):
        tables.read_csv(tmp_path / "x.csv")
    (tmp_path / "r.csv").write_text("\n".join(lines[:3] + [lines[3] + ",1"] + lines[4:]))
    with pytest.raises(KneeprepError, match="data row 1 has"):
        tables.read_csv(tmp_path / "r.csv")
    with pytest.raises(KneeprepError, match="time_s must increase"):
        t2 = dict(tab)
        t2["time_s"] = t2["time_s"][::-1].copy()
        tables.read_csv(tables.write_csv(tmp_path / "t.csv", t2))
    with pytest.raises(KneeprepError, match="no such table"):
        tables.read_csv(tmp_path / "none.csv")
    with pytest.raises(KneeprepError, match="unit suffix"):
        tables.write_csv(tmp_path / "w.csv", {"time_s": [0.0], "flex": [1.0]})
    assert not (tmp_path / "w.csv").exists()


def test_measured_trial_csv_reads_like_simulated(tmp_path):
    """A measured trial written by hand (other column order, no metadata, integers) reads the same way."""
    cols = ["time_s", "tf_anterior_mm", "tf_flexion_deg", "tf_valgus_deg", "tf_external_deg", "tf_lateral_mm",
            "tf_superior_mm", "applied_anterior_N"]
    rows = ["0,1,0,0,0,0,0,0", "0.5,2.5,30,1,2,0,0,80", "1.0,1,60,1,3,0,-1,0"]
    (tmp_path / "meas.csv").write_text(",".join(cols) + "\n" + "\n".join(rows) + "\n")
    t = tables.read_csv(tmp_path / "meas.csv")
    assert t["tf_flexion_deg"].tolist() == [0.0, 30.0, 60.0]
    assert "pf_flexion_deg" not in t
    (tmp_path / "pf.csv").write_text(",".join(cols + ["pf_flexion_deg"]) + "\n" + "\n".join(r + ",1" for r in rows))
    with pytest.raises(KneeprepError, match="pf_lateral_spin_deg"):
        tables.read_csv(tmp_path / "pf.csv")


def test_dynamic_mri_passive_trial(tmp_path):
    """Real data: the lenhart2015 passive dynamic-MRI trial (measured, 60 frames). What the data says (checked
    by eye when writing this): the knee flexes from 26 to 46 deg, extends to 9 deg and flexes back to 25 deg;
    varus-valgus stays within +-2 deg, tibial translations within a few mm, the patella flexes with the knee."""
    tab = tables.sto_kinematics(DATA / "passive_body_transformations.sto", "right")
    fl = tab["tf_flexion_deg"]
    assert len(fl) == 60 and tab["time_s"][0] == 1.0
    assert 45.0 < fl.max() < 48.0 and 8.0 < fl.min() < 11.0
    imax, imin = int(np.argmax(fl)), int(np.argmin(fl))
    assert 10 < imax < 20 < 30 < imin < 45
    # flexion and extension phases are monotone when smoothed over 3 frames (measurement noise ~1 deg)
    sm = np.convolve(fl, np.ones(3) / 3, mode="valid")
    assert (np.diff(sm[:imax - 3]) > -0.5).all() and (np.diff(sm[imax + 1:imin - 2]) < 0.5).all()
    assert np.abs(tab["tf_valgus_deg"]).max() < 3.0
    assert np.abs(tab["tf_external_deg"]).max() < 6.0
    for k in ("tf_lateral_mm", "tf_anterior_mm", "tf_superior_mm"):
        assert np.abs(tab[k]).max() < 6.0, k
    # patellar flexion tracks knee flexion (roughly 0.6-0.9 x TF flexion) and tilt stays small
    r = np.corrcoef(fl, tab["pf_flexion_deg"])[0, 1]
    assert r > 0.95
    slope = np.polyfit(fl, tab["pf_flexion_deg"], 1)[0]
    assert 0.5 < slope < 1.0
    assert np.abs(tab["pf_lateral_tilt_deg"]).max() < 10.0
    # the measured frames become a valid kinematics CSV, read back exactly
    p = tables.write_csv(tmp_path / "passive.csv", tab, meta={"source": "lenhart2015 passive dynamic MRI"})
    back = tables.read_csv(p)
    for k in tab:
        np.testing.assert_array_equal(back[k], tab[k])


def test_dynamic_mri_elastic_trial_patella_lost():
    """The elastic trial's tibiofemoral kinematics are plausible (5..52 deg flexion), but its patella frames
    drift to 150+ deg tilt and 60 mm shift: they are not usable (documented in tests/data/post/SOURCE.md)."""
    tab = tables.sto_kinematics(DATA / "elastic_body_transformations.sto", "right")
    assert 50.0 < tab["tf_flexion_deg"].max() < 53.0 and 4.0 < tab["tf_flexion_deg"].min() < 7.0
    assert np.abs(tab["tf_valgus_deg"]).max() < 4.0
    assert np.abs(tab["pf_lateral_tilt_deg"]).max() > 90.0


def test_sto_errors(tmp_path):
    (tmp_path / "a.sto").write_text("nRows=1\ntime\tx\n1\t2\n")
    with pytest.raises(KneeprepError, match="endheader"):
        tables.read_sto_transforms(tmp_path / "a.sto")
    (tmp_path / "b.sto").write_text("endheader\ntime\tfoo\n1\t2\n")
    with pytest.raises(KneeprepError, match="_T11"):
        tables.read_sto_transforms(tmp_path / "b.sto")
    hdr = "\t".join(["time"] + [f"b_T{r}{c}" for r in range(1, 5) for c in range(1, 5)])
    bad = "\t".join(["1"] + ["2"] * 16)
    (tmp_path / "c.sto").write_text(f"endheader\n{hdr}\n{bad}\n")
    with pytest.raises(KneeprepError, match="not orthonormal"):
        tables.read_sto_transforms(tmp_path / "c.sto")
    with pytest.raises(KneeprepError, match="no body 'femur_distal_r'"):
        ok = "\t".join(["1"] + [str(v) for v in np.eye(4).ravel()])
        (tmp_path / "d.sto").write_text(f"endheader\n{hdr}\n{ok}\n")
        tables.sto_kinematics(tmp_path / "d.sto")


def test_transforms_csv_reads_like_sto(tmp_path):
    """The sample_images CSV layout of the body transforms (mm, '_mm' translation columns) gives the same table."""
    from kneeprep.post.trials import transforms_kinematics
    t, T = tables.read_sto_transforms(DATA / "passive_body_transformations.sto")
    hdr = ["frame"]
    cols = [t]
    for b, M in T.items():
        for r in range(4):
            for c in range(4):
                hdr.append(f"{b}_T{r + 1}{c + 1}" + ("_mm" if c == 3 and r < 3 else ""))
                cols.append(M[:, r, c])
    body = "\n".join(",".join(repr(float(v)) for v in row) for row in np.array(cols).T)
    (tmp_path / "p.csv").write_text("# comment line\n" + ",".join(hdr) + "\n" + body + "\n")
    a = transforms_kinematics(tmp_path / "p.csv")
    b = transforms_kinematics(DATA / "passive_body_transformations.sto")
    assert list(a) == list(b)
    for k in a:
        np.testing.assert_allclose(a[k], b[k], atol=1e-9, err_msg=k)


def test_anatomical_frame_override_moves_only_translations():
    model, res, truth = make_case("right", n=9)
    A = model.body("patella").anatomical_frame.copy()
    A2 = A.copy()
    A2[:3, 3] = A[:3, 3] + A[:3, 0] * 10.0             # origin 10 mm further anterior on the patella
    a = tables.kinematics_table(model, res)
    b = tables.kinematics_table(model, res, anatomical={"patella": A2})
    for k in ("pf_flexion_deg", "pf_lateral_spin_deg", "pf_lateral_tilt_deg", "tf_anterior_mm"):
        np.testing.assert_allclose(b[k], a[k], atol=1e-9)
    assert np.abs(b["pf_anterior_mm"] - a["pf_anterior_mm"]).max() > 1.0

"""Assembly: bodies and mass properties, contact laws, bad input, the assemble and deck stages."""
import shutil

import numpy as np
import pytest

from kneeprep.errors import KneeprepError
from kneeprep.model.assemble import LENHART2015_DIR, build_lenhart2015_model, build_model, lenhart2015_surfaces
from kneeprep.model.contact import elastic_foundation_stiffness, law_from_params, mass_properties, pressure
from kneeprep.model.model import ContactPair, TriSurface
from kneeprep.model.params import ContactLawParams, ContactParams, LigamentsParams


def _box(lo, hi):
    import trimesh
    m = trimesh.creation.box(bounds=[lo, hi])
    return TriSurface(np.asarray(m.vertices), np.asarray(m.faces))


def test_mass_properties_boxes_analytic():
    rho = 1.9e-9
    a, b, c = 10.0, 20.0, 30.0
    mp = mass_properties([_box([0, 0, 0], [a, b, c])], rho)
    m = a * b * c * rho
    assert mp["mass"] == pytest.approx(m, rel=1e-12)
    np.testing.assert_allclose(mp["com"], [a / 2, b / 2, c / 2])
    np.testing.assert_allclose(np.diag(mp["inertia"]), m / 12 * np.array([b * b + c * c, a * a + c * c, a * a + b * b]),
                               rtol=1e-10)
    # two unit-density cubes 10 mm apart along x: parallel-axis theorem about the common com
    two = mass_properties([_box([0, 0, 0], [1, 1, 1]), _box([10, 0, 0], [11, 1, 1])], 1.0)
    assert two["mass"] == pytest.approx(2.0)
    np.testing.assert_allclose(two["com"], [5.5, 0.5, 0.5])
    assert two["inertia"][1, 1] == pytest.approx(2 * (1 / 6) + 2 * 25.0)
    assert two["inertia"][0, 0] == pytest.approx(2 * (1 / 6))


def test_pressure_laws():
    k = elastic_foundation_stiffness(5.0, 0.45, 4.0)
    assert k == pytest.approx(5.0 * 0.55 / (1.45 * 0.1) / 4.0)
    lin = ContactPair("a", ("f", "s"), ("t", "s"), "linear", {"stiffness": k})
    np.testing.assert_allclose(pressure(lin, [-0.1, 0.0, 0.2]), [0, 0, 0.2 * k])
    ex = ContactPair("b", ("f", "s"), ("t", "s"), "exponential", {"p0": 2.0, "c0": 0.1})
    p = pressure(ex, [-0.2, -0.1, 0.0, 0.05])
    assert p[0] == 0 and p[1] == pytest.approx(0.0, abs=1e-12) and p[2] == pytest.approx(2.0) and p[3] > 2.0
    law, par, table, mu = law_from_params(ContactLawParams(law="tabular", overclosure=[0, 0.1, 0.3],
                                                           pressure=[0, 1.0, 5.0]))
    tab = ContactPair("c", ("f", "s"), ("t", "s"), law, par, table, mu)
    np.testing.assert_allclose(pressure(tab, [0.05, 0.2, 0.5]), [0.5, 3.0, 9.0])
    with pytest.raises(KneeprepError, match="tabular"):
        law_from_params(ContactLawParams(law="tabular", overclosure=[0, 0.1], pressure=[1, 2]))


@pytest.fixture(scope="module")
def lenhart():
    return build_lenhart2015_model()


def test_lenhart2015_model_structure(lenhart):
    m = lenhart
    assert [b.name for b in m.bodies] == ["femur", "tibia", "patella"]
    assert m.body("femur").fixed and not m.body("tibia").fixed
    assert set(m.body("tibia").surfaces) == {"bone", "fibula", "medial_tibial_cartilage", "lateral_tibial_cartilage"}
    assert {c.name for c in m.contacts} == {"tf_medial", "tf_lateral", "pf"}
    c = {c.name: c for c in m.contacts}["pf"]
    assert c.master == ("femur", "femoral_cartilage") and c.slave == ("patella", "patellar_cartilage")
    assert c.friction == 0.01 and c.params["stiffness"] == pytest.approx(elastic_foundation_stiffness(5, 0.45, 4))
    # patella: volume of the closed bone x 1.9e-9 tonne/mm^3 (about 2 g/cm^3 bone)
    import trimesh
    pm = trimesh.Trimesh(m.body("patella").surfaces["bone"].vertices, m.body("patella").surfaces["bone"].faces)
    assert m.body("patella").mass == pytest.approx(pm.volume * 1.9e-9, rel=1e-9)
    np.testing.assert_allclose(m.body("patella").anatomical_frame[:3, 3], [53.0, 5.0, 4.0])
    np.testing.assert_allclose(m.body("tibia").anatomical_frame, np.eye(4))
    from kneeprep.formats.check import check_model
    assert check_model(m) == []


def test_bad_input_duplicate_zero_length_unknown(tmp_path):
    from functools import partial

    from kneeprep.model.params import MaterialsParams
    surfs = lenhart2015_surfaces()
    build = partial(build_model, materials=MaterialsParams(anatomical_frames="identity"))
    with pytest.raises(KneeprepError, match="duplicate structure"):
        build(surfs, ligaments=LigamentsParams(structures=["LCL", "LCL"]))
    with pytest.raises(KneeprepError, match="unknown structure"):
        build(surfs, ligaments=LigamentsParams(structures=["XCL"]))
    with pytest.raises(KneeprepError, match="unknown pair"):
        build(surfs, ligaments=LigamentsParams(structures=[]), contact=ContactParams(pairs=["tf_middle"]))
    src = (LENHART2015_DIR / "ligaments" / "ligaments_lenhart2015.csv").read_text().splitlines()
    head, row = src[0], src[1].split(",")
    row[7:10] = row[3:6]  # tibial point = femoral point: zero length
    bad = tmp_path / "zero.csv"
    bad.write_text(head + "\n" + ",".join(row) + "\n")
    with pytest.raises(KneeprepError, match="length"):
        build(surfs, ligaments=LigamentsParams(source="table", table=bad))
    dup = tmp_path / "dup.csv"
    dup.write_text("\n".join([head, src[1], src[1]]) + "\n")
    with pytest.raises(KneeprepError, match="duplicate bundle"):
        build(surfs, ligaments=LigamentsParams(source="table", table=dup))
    with pytest.raises(KneeprepError, match="rigid transform"):
        build(surfs, ligaments=LigamentsParams(structures=[]),
              materials=MaterialsParams(anatomical_frames="identity", frames={"tibia": np.diag([2.0, 1, 1, 1]).tolist()}))
    with pytest.raises(KneeprepError, match="no surface for bone"):
        build({k: v for k, v in surfs.items() if k != "tibia"})


@pytest.mark.slow
def test_assemble_and_deck_stages(tmp_path):
    from kneeprep.formats.native import read_kdeck
    from kneeprep.layout import Layout
    from kneeprep.model.assemble import run_assemble, run_decks
    from kneeprep.specimen import load_specimen
    spec = load_specimen(LENHART2015_DIR / "specimen.yaml")
    layout = Layout.of(tmp_path / "out")
    layout.surfaces.mkdir(parents=True)
    for s, p in spec.data.surfaces.files.items():  # what the surfaces stage does for a surface specimen
        shutil.copyfile(p, layout.surface(s))
    summary = run_assemble(spec, layout, layout.assemble)
    assert summary["springs"] == 75 and summary["estimated"] == 0
    import json
    rep = json.loads((layout.assemble / "assemble_report.json").read_text())
    assert len(rep["springs"]) == 75 and all("strain_ref" in r and "estimated" in r for r in rep["springs"])
    base = read_kdeck(layout.model)
    assert len(base.springs) == 75 and not base.steps
    done = run_decks(layout.model, spec.data.cases[:2], spec.data.conditions, layout.root)
    assert set(done) == {f"{c}/{k}" for c in ("intact", "acl_deficient") for k in ("anterior_laxity_peer", "passive_flexion")}
    acld = read_kdeck(layout.kdeck("acl_deficient", "anterior_laxity_peer"))
    assert not any(s.structure.startswith("ACL") for s in acld.springs) and len(acld.springs) == 63
    assert acld.meta["condition"] == "acl_deficient" and acld.total_time() == pytest.approx(3.0)
    assert layout.inp("intact", "passive_flexion").exists()


@pytest.mark.parametrize("side", ["right", "left"])
def test_atlas_frames_and_ligaments_for_a_scanner_frame_knee(side):
    """The lenhart2015 knee moved into a supine-CT LPS pose (and mirrored into a left knee):
    atlas ICP recovers its anatomical frames and atlas attachments, and the laxity load
    directions follow (anterior force along the moved anterior axis)."""
    from kneeprep.model.library import _ANAT_TO_LPS, atlas_bundles_for, read_ligament_table
    from kneeprep.model.loads import directions, make_case
    from kneeprep.model.params import MaterialsParams
    surfs = lenhart2015_surfaces()
    M = np.diag([1.0, 1.0, -1.0]) if side == "left" else np.eye(3)  # mirror: a left knee
    R = _ANAT_TO_LPS @ M
    t = np.array([-80.0, 40.0, 950.0])
    moved = {}
    for k, v in surfs.items():
        f = v.faces[:, ::-1] if side == "left" else v.faces  # keep outward normals after mirroring
        moved[k] = TriSurface(v.vertices @ R.T + t, f.copy())
    model, rep = build_model(moved, side=side, ligaments=LigamentsParams(structures=["ACLam", "MCL"]),
                             materials=MaterialsParams(anatomical_frames="atlas"))
    for b in ("femur", "tibia", "patella"):
        F = model.body(b).anatomical_frame
        np.testing.assert_allclose(F[:3, 0], R[:, 0], atol=1e-6)   # anterior
        np.testing.assert_allclose(F[:3, 1], R[:, 1], atol=1e-6)   # superior
        assert np.linalg.det(F[:3, :3]) == pytest.approx(1.0)
    d = directions(model, side)
    lateral_true = R @ np.array([0, 0, 1.0])  # atlas +z is lateral (right knee), mirrored with the knee
    np.testing.assert_allclose(d["lateral"], lateral_true, atol=1e-6)
    table = read_ligament_table()
    rows = {r.bundle: r for st in ("ACLam", "MCL") for r in atlas_bundles_for(st, table)}
    err = max(np.linalg.norm(s.b.point - (R @ rows[s.name].point_b + t)) for s in model.springs)
    assert err < 0.5 and all(s.estimated for s in model.springs)
    m = make_case(model, {"kind": "laxity", "name": "ap", "dof": "ap", "flexion_deg": [30]})
    ld = [x for x in m.loads if x.name == "laxity_anterior_force"][0]
    np.testing.assert_allclose(ld.vector, R[:, 0], atol=1e-6)


def test_run_assemble_with_landmarks_and_atlas(tmp_path):
    """A specimen.yaml with a landmark CSV: PT from digitized regions, ACLam from the atlas."""
    import json

    import yaml

    from kneeprep.layout import Layout
    from kneeprep.model.assemble import run_assemble
    from kneeprep.model.library import atlas_bundles_for, read_ligament_table
    from kneeprep.specimen import load_specimen
    rows = atlas_bundles_for("PT", read_ligament_table())
    lines = ["name,x,y,z,frame"]
    for i, r in enumerate(rows[:3]):
        lines.append(f"PT_patella_{i + 1},{r.point_a[0]},{r.point_a[1]},{r.point_a[2]},LPS")
        lines.append(f"PT_tibia_{i + 1},{r.point_b[0]},{r.point_b[1]},{r.point_b[2]},LPS")
    (tmp_path / "landmarks.csv").write_text("\n".join(lines) + "\n")
    files = {"femur": "femur_subchondral_bone.stl", "tibia": "tibia.stl", "patella": "patella.stl",
             "femoral_cartilage": "femoral_cartilage.stl", "medial_tibial_cartilage": "medial_tibial_cartilage.stl",
             "lateral_tibial_cartilage": "lateral_tibial_cartilage.stl", "patellar_cartilage": "patellar_cartilage.stl"}
    doc = {"specimen": {"id": "lm_test", "side": "right"},
           "surfaces": {"files": {k: str(LENHART2015_DIR / "surfaces" / v) for k, v in files.items()}},
           "structures": list(files), "landmarks": {"path": "landmarks.csv"},
           "ligaments": {"structures": ["PT", "ACLam"], "overrides": {"PT": {"n_bundles": 4}}},
           "materials": {"anatomical_frames": "identity"}, "menisci": {"enabled": False}}
    (tmp_path / "specimen.yaml").write_text(yaml.safe_dump(doc))
    spec = load_specimen(tmp_path / "specimen.yaml")
    layout = Layout.of(tmp_path / "out")
    layout.surfaces.mkdir(parents=True)
    for s, p in spec.data.surfaces.files.items():
        shutil.copyfile(p, layout.surface(s))
    summary = run_assemble(spec, layout, layout.assemble)
    assert summary["springs"] == 4 + 6 and summary["estimated"] == 6
    rep = json.loads((layout.assemble / "assemble_report.json").read_text())
    pt = [r for r in rep["springs"] if r["structure"] == "PT"]
    acl = [r for r in rep["springs"] if r["structure"] == "ACLam"]
    assert len(pt) == 4 and all(not r["estimated"] and r["source"] == "landmarks" for r in pt)
    assert all(r["estimated"] and r["source"] == "atlas" for r in acl)
    # PT reference strain: the library default (mean of the lenhart2015 SIMM values)
    assert all(r["strain_ref"] == pytest.approx(0.0117, abs=1e-9) for r in pt)


def test_closed_cartilage_shell_master_becomes_bone_plus_cartilage():
    """A 2 mm closed cartilage shell as contact master: a slave point 1.5 mm under the articular
    surface is nearer the shell's bone-side face, so the shell's signed distance says 0.5 mm and
    pushes it out through the far side.  The bone + cartilage solid measures 1.5 mm from the
    articular surface.  Open sheets (lenhart2015) are kept."""
    import trimesh

    from kneeprep.model.assemble import bone_with_cartilage, solid_contact_masters
    from kneeprep.model.model import Model, RigidBody
    bone, cart = _box([0, 0, 0], [20, 20, 10]), _box([2, 2, 10], [18, 18, 12])
    p = np.array([[10.0, 10.0, 10.5]])
    shell = trimesh.proximity.signed_distance(trimesh.Trimesh(cart.vertices, cart.faces), p)[0]
    u = bone_with_cartilage(bone, cart)
    solid = trimesh.proximity.signed_distance(trimesh.Trimesh(u.vertices, u.faces), p)[0]
    assert shell == pytest.approx(0.5, abs=1e-9) and solid == pytest.approx(1.5, abs=1e-9)
    assert trimesh.Trimesh(u.vertices, u.faces).volume == pytest.approx(20 * 20 * 10 + 16 * 16 * 2, rel=1e-9)
    bodies = [RigidBody("femur", 1e-4, np.zeros(3), np.eye(3) * 1e-3, surfaces={"bone": bone, "femoral_cartilage": cart},
                        fixed=True),
              RigidBody("tibia", 1e-4, np.zeros(3), np.eye(3) * 1e-3,
                        surfaces={"bone": _box([0, 0, -20], [20, 20, -1]),
                                  "medial_tibial_cartilage": _box([2, 2, -1], [9, 18, 0])})]
    m = Model(name="t", bodies=bodies)
    m.contacts.append(ContactPair("tf_medial", ("femur", "femoral_cartilage"), ("tibia", "medial_tibial_cartilage"),
                                  "linear", {"stiffness": 4.7}))
    assert solid_contact_masters(m) == {"tf_medial": "femoral_cartilage_on_bone"}
    assert m.contacts[0].master == ("femur", "femoral_cartilage_on_bone")
    # an open articular sheet (the lenhart2015 femoral cartilage) is left as it is
    lm = build_lenhart2015_model(patella=False)
    assert all(c.master == ("femur", "femoral_cartilage") for c in lm.contacts)

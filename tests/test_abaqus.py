"""Abaqus/CalculiX .inp writer: mesh read back by meshio (independent parser), keywords and
values read back by our own parser and checked against the Model and independent formulas."""
from pathlib import Path

import meshio
import numpy as np
import pytest

from kneeprep.errors import DeckError
from kneeprep.formats import abaqus as A
from kneeprep.formats.abaqus import find_keywords, inp_mesh, read_inp, write_inp
from kneeprep.formats.examples import MENISCUS_CONSTANTS, tiny_model

DATA = Path(__file__).parent / "data" / "formats"
PROV = {"specimen": "s1", "condition": "intact", "case": "ap80", "source_hashes": {"model.kdeck": "cd" * 32}}


@pytest.fixture
def deck(tmp_path):
    p = tmp_path / "tiny.inp"
    notes = write_inp(tiny_model(), p, provenance=PROV)
    return p, notes, read_inp(p)


def _mesh_only(src: Path, dst: Path):
    """Keep the *NODE block and the *ELEMENT blocks of types meshio knows (a line filter, so
    meshio parses every number itself)."""
    keep, out = False, []
    for line in src.read_text().splitlines():
        if line.startswith("*") and not line.startswith("**"):
            kw = line.upper()
            keep = kw.startswith("*NODE") and not kw.startswith("*NODE ") or (
                kw.startswith("*ELEMENT,") and any(f"TYPE={t}," in kw.replace(" ", "") + ","
                                                   for t in ("R3D3", "S3", "C3D8R", "C3D8")))
        if keep:
            out.append(line)
    dst.write_text("\n".join(out) + "\n")


@pytest.mark.parametrize("dialect", ["abaqus", "calculix"])
def test_meshio_reads_the_same_mesh(tmp_path, dialect):
    m = tiny_model()
    p = tmp_path / "tiny.inp"
    write_inp(m, p, dialect=dialect)
    _mesh_only(p, tmp_path / "mesh.inp")
    mesh = meshio.read(tmp_path / "mesh.inp", file_format="abaqus")
    tri = np.concatenate([c.data for c in mesh.cells if c.type == "triangle"])
    hexa = np.concatenate([c.data for c in mesh.cells if c.type == "hexahedron"])
    want_tri = np.concatenate([s.vertices[s.faces] for b in m.bodies for s in b.surfaces.values()])
    h = m.hex_bodies[0]
    tol = 0 if dialect == "abaqus" else 1e-12   # abaqus: exact repr; calculix: 20-character fields
    np.testing.assert_allclose(mesh.points[tri], want_tri, rtol=tol, atol=0)
    np.testing.assert_allclose(mesh.points[hexa], h.nodes[h.elements], rtol=tol, atol=0)
    if dialect == "abaqus":
        assert np.array_equal(mesh.points[tri], want_tri)


def test_heading_and_provenance(deck):
    p, notes, parsed = deck
    assert notes == []
    kw = parsed["keywords"]
    assert kw[0]["keyword"] == "HEADING" and "kneeprep model tiny" in kw[0]["data"][0]
    assert "provenance specimen: s1" in parsed["comments"]
    assert f"source sha256 model.kdeck: {'cd' * 32}" in parsed["comments"]


def test_nodes_exact_and_rigid_bodies(deck):
    p, _, parsed = deck
    m = tiny_model()
    nodes, elements = inp_mesh(parsed)
    for b in m.bodies:
        ref = find_keywords(parsed, "NSET", nset=f"{b.name}_REF")[0]["data"][0][0]
        assert np.array_equal(nodes[ref], b.com)            # REF NODE at the centre of mass
        rb = [k for k in find_keywords(parsed, "RIGID BODY") if int(k["params"]["REF NODE"]) == ref]
        assert len(rb) == 1 and rb[0]["params"]["ELSET"] == f"{b.name}_SURF"
        if not b.fixed:
            assert find_keywords(parsed, "MASS", elset=f"{b.name}_MASS")[0]["data"][0][0] == b.mass
            I = b.inertia
            rot = find_keywords(parsed, "ROTARY INERTIA", elset=f"{b.name}_INERTIA")[0]["data"][0]
            assert rot == [I[0, 0], I[1, 1], I[2, 2], I[0, 1], I[0, 2], I[1, 2]]
    assert "R3D3" in elements and "C3D8R" in elements and "CONN3D2" in elements
    # fixed femur: its reference node is encastred
    ref_f = find_keywords(parsed, "NSET", nset="femur_REF")[0]["data"][0][0]
    assert any(row == [ref_f, "ENCASTRE"] for k in find_keywords(parsed, "BOUNDARY") for row in k["data"])


def _blankevoort(e, k, el):
    # written out independently of kneeprep: tension-only, quadratic toe up to 2 e_l
    out = []
    for x in e:
        if x <= 0:
            out.append(0.0)
        elif x <= 2 * el:
            out.append(0.25 * k * x * x / el)
        else:
            out.append(k * x - k * el)
    return np.array(out)


def test_connector_table_is_the_blankevoort_law(deck):
    p, _, parsed = deck
    m = tiny_model()
    s = m.springs[0]
    beh = find_keywords(parsed, "CONNECTOR ELASTICITY")
    assert beh[0]["params"]["NONLINEAR"] is True and beh[0]["params"]["COMPONENT"] == "1"
    tab = np.array(beh[0]["data"], float)           # force, elongation from the reference length
    L_ref = np.linalg.norm(s.b.point - s.a.point)
    strain = (L_ref + tab[:, 1]) / s.slack_length - 1
    np.testing.assert_allclose(tab[:, 0], _blankevoort(strain, s.stiffness, s.linear_strain), rtol=1e-12, atol=1e-9)
    assert np.all(np.diff(tab[:, 1]) > 0)
    toe = (strain > 1e-12) & (strain <= 2 * s.linear_strain + 1e-12)
    assert toe.sum() == 20 and strain.min() <= -0.99        # 20 toe points, compression covered
    # the section is AXIAL and the element joins the two attachment nodes
    sec = find_keywords(parsed, "CONNECTOR SECTION", elset="SPR_ACLam_1")[0]
    assert sec["data"] == [["AXIAL"]]
    nodes, elements = inp_mesh(parsed)
    (_, _, conn), = [e for e in elements["CONN3D2"] if e[0] == "SPR_ACLam_1"]
    assert np.array_equal(nodes[conn[0]], s.a.point) and np.array_equal(nodes[conn[1]], s.b.point)
    # damping c_d k / L0
    damp = find_keywords(parsed, "CONNECTOR DAMPING")[0]["data"][0][0]
    assert damp == pytest.approx(s.damping * s.stiffness / s.slack_length, rel=1e-15)
    # the linear horn spring: F = k (L - L_rest) at every table point
    tab2 = np.array(beh[1]["data"], float)
    h = m.springs[1]
    L2 = np.linalg.norm(h.b.point - h.a.point)
    np.testing.assert_allclose(tab2[:, 0], h.stiffness * (L2 + tab2[:, 1] - h.slack_length), rtol=1e-12)


def test_spring_table_exact_at_points_and_close_between():
    s = tiny_model().springs[0]
    tab = A.spring_table(s, 30.0, toe_points=20)
    u = np.linspace(tab[1, 1], tab[-1, 1], 2001)
    e = (30.0 + u) / s.slack_length - 1
    interp = np.interp(u, tab[:, 1], tab[:, 0])
    exact = _blankevoort(e, s.stiffness, s.linear_strain)
    # piecewise-linear chord of a parabola: max error k h^2 / (16 e_l), h = 2 e_l / 20
    h = 2 * s.linear_strain / 20
    assert np.max(np.abs(interp - exact)) <= s.stiffness * h * h / (16 * s.linear_strain) * (1 + 1e-9)


def test_materials_and_orientation(deck):
    p, _, parsed = deck
    m = tiny_model()
    fung = find_keywords(parsed, "ANISOTROPIC HYPERELASTIC")[0]
    assert "FUNG-ORTHOTROPIC" in fung["params"]
    row = fung["data"][0] + fung["data"][1]
    c = MENISCUS_CONSTANTS
    # independent small-strain stiffness: inverse of the engineering-constant compliance
    S = np.zeros((3, 3))
    S[0] = [1 / c["E1"], -c["nu12"] / c["E1"], -c["nu13"] / c["E1"]]
    S[1] = [-c["nu12"] / c["E1"], 1 / c["E2"], -c["nu23"] / c["E2"]]
    S[2] = [-c["nu13"] / c["E1"], -c["nu23"] / c["E2"], 1 / c["E3"]]
    C = np.linalg.inv(S)
    want = [C[0, 0], C[0, 1], C[1, 1], C[0, 2], C[1, 2], C[2, 2], 2 * c["G12"], 2 * c["G13"], 2 * c["G23"], c["c"]]
    np.testing.assert_allclose(row[:10], want, rtol=1e-12)
    assert row[10] == pytest.approx(2 * S.sum(), rel=1e-12)        # D = 2 / K, K = 1 / sum(S)
    el = find_keywords(parsed, "ELASTIC")
    assert el[0]["data"] == [[10.0, 0.3]]
    dist = find_keywords(parsed, "DISTRIBUTION", name="medial_meniscus_ORI_DIST")[0]
    h = m.hex_bodies[0]
    first = [e for e in inp_mesh(parsed)[1]["C3D8R"]][0][1]
    for row in dist["data"][1:]:
        ax = h.element_axes[row[0] - first]
        assert row[1:] == [*ax[0], *ax[1]]
    sec = find_keywords(parsed, "SOLID SECTION")[0]["params"]
    assert sec == {"ELSET": "medial_meniscus", "MATERIAL": "meniscus", "ORIENTATION": "medial_meniscus_ORI"}


def test_contact_amplitude_steps_loads(deck):
    p, _, parsed = deck
    beh = {k["params"]["PRESSURE-OVERCLOSURE"]: k["data"] for k in find_keywords(parsed, "SURFACE BEHAVIOR")}
    assert beh["LINEAR"] == [[50.0]]
    assert beh["EXPONENTIAL"] == [[0.1, 10.0]]                      # c0, p0
    assert beh["TABULAR"] == [[0.0, -0.1], [0.5, 0.0], [10.0, 0.5]]   # pressure, overclosure
    pairs = [k["data"][0] for k in find_keywords(parsed, "CONTACT PAIR")]
    assert pairs == [["femur_cartilage_SURF", "tibia_cartilage_SURF"],
                     ["medial_meniscus_bottom_SURF", "tibia_cartilage_SURF"],
                     ["patella_bone_SURF", "femur_bone_SURF"]]
    assert find_keywords(parsed, "FRICTION")[0]["data"] == [[0.01]]
    amp = find_keywords(parsed, "AMPLITUDE", name="ramp")[0]
    assert amp["params"]["TIME"].upper() == "TOTAL TIME"
    assert amp["data"] == [[0.0, 0.0, 0.1, 0.0, 0.3, 1.0]]
    steps = find_keywords(parsed, "STEP")
    assert [s["params"]["NAME"] for s in steps] == ["settle", "load"]
    dyn = find_keywords(parsed, "DYNAMIC")
    assert all("EXPLICIT" in d["params"] for d in dyn)
    assert [d["data"][0][1] for d in dyn] == [0.1, 0.2]
    assert find_keywords(parsed, "FIXED MASS SCALING")[0]["params"]["DT"] == "1e-06"
    # the AP force: 80 N along y, on a node at the load point
    nodes, _ = inp_mesh(parsed)
    cl = [k for k in find_keywords(parsed, "CLOAD") if k["params"].get("AMPLITUDE") == "ramp" and k["data"]]
    (node, dof, val), = [r for k in cl for r in k["data"] if r[1] == 2 and "FOLLOWER" not in k["params"]]
    assert val == 80.0 and np.array_equal(nodes[node], [0.0, 0.0, -300.0])
    # the IE torque follows the tibia: moment dof 6 on the tibia reference node
    ref_t = find_keywords(parsed, "NSET", nset="tibia_REF")[0]["data"][0][0]
    fol = [r for k in cl if "FOLLOWER" in k["params"] for r in k["data"]]
    assert fol == [[ref_t, 6, 8000.0]]
    # prescribed flexion and quadriceps excursion as connector motions
    mot = [k["data"][0] for k in find_keywords(parsed, "CONNECTOR MOTION") if k["data"]]
    assert ["LOAD_flexion", 4, 0.5] in mot and ["LOAD_quadriceps", 1, -5.0] in mot
    assert find_keywords(parsed, "CONNECTOR SECTION", elset="LOAD_flexion")[0]["data"][0] == ["CARTESIAN", "CARDAN"]


def test_calculix_dialect(tmp_path):
    p = tmp_path / "tiny_ccx.inp"
    notes = write_inp(tiny_model(), p, dialect="calculix")
    parsed = read_inp(p)
    _, elements = inp_mesh(parsed)
    assert set(elements) == {"S3", "C3D8R", "SPRINGA", "MASS"}
    assert find_keywords(parsed, "ELASTIC", type="ENGINEERING CONSTANTS")[0]["data"] == [
        [27.5, 27.5, 125.0, 0.33, 0.1, 0.1, 12.5, 2.0], [2.0]]
    assert not find_keywords(parsed, "ANISOTROPIC HYPERELASTIC")
    rb = find_keywords(parsed, "RIGID BODY")
    assert all({"NSET", "REF NODE", "ROT NODE"} <= set(k["params"]) for k in rb)
    # every number after the heading fits CalculiX's 20-character number fields
    text = p.read_text()
    for line in text.splitlines()[2:]:
        if not line.startswith("*"):
            nums = [t.strip() for t in line.split(",") if t.strip() and (t.strip()[0].isdigit() or t.strip()[0] in "+-.")]
            assert all(len(t) <= 20 for t in nums), line
    # what CalculiX cannot run is reported, not silently dropped
    assert any("tabular pressure-overclosure" in n for n in notes)
    assert any("actuator" in n for n in notes)
    assert "** NOT WRITTEN:" in text
    # the mass points reproduce mass, centre of mass and inertia of the tibia
    b = tiny_model().bodies[1]
    pts = A.inertia_points(b.mass, b.com, b.inertia)
    r = pts - b.com
    I = (b.mass / 6) * sum(np.dot(x, x) * np.eye(3) - np.outer(x, x) for x in r)
    np.testing.assert_allclose(I, b.inertia, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(pts.mean(axis=0), b.com, atol=1e-12)


def test_writer_refuses_bad_input(tmp_path):
    m = tiny_model()
    m.springs[0].stiffness = -1.0
    with pytest.raises(DeckError, match="springs/ACLam_1: stiffness"):
        write_inp(m, tmp_path / "x.inp")
    with pytest.raises(DeckError, match="dialect"):
        write_inp(tiny_model(), tmp_path / "x.inp", dialect="nastran")
    with pytest.raises(DeckError, match="CalculiX has neither"):
        write_inp(tiny_model(), tmp_path / "x.inp", dialect="calculix", material_form="hyperelastic")
    m = tiny_model()
    m.bodies[2].name = "FEMUR"          # Abaqus names are case-insensitive
    for s in m.contacts:
        s.slave = ("FEMUR", s.slave[1]) if s.slave[0] == "patella" else s.slave
    m.loads[3].body = "FEMUR"
    m.loads[3].relative_to = "tibia"
    with pytest.raises(DeckError, match="case-insensitive"):
        write_inp(m, tmp_path / "x.inp")
    assert not (tmp_path / "x.inp").exists()


def test_parser_on_hand_written_fragment():
    parsed = read_inp(DATA / "fragment.inp")
    kws = [k["keyword"] for k in parsed["keywords"]]
    assert kws == ["HEADING", "NODE", "ELEMENT", "MATERIAL", "ELASTIC", "DYNAMIC", "AMPLITUDE"]
    el = parsed["keywords"][2]
    assert el["params"] == {"TYPE": "c3d8r", "ELSET": "block"}
    assert el["data"] == [[1, 1, 2, 3, 4, 5, 6, 7, 8]]
    assert parsed["keywords"][5]["data"] == [[None, 0.25]]
    assert parsed["keywords"][6]["params"] == {"NAME": "a1", "TIME": "total time"}
    nodes, elements = inp_mesh(parsed)
    assert len(nodes) == 8 and elements["C3D8R"][0][2] == [1, 2, 3, 4, 5, 6, 7, 8]
    assert parsed["comments"] == ["a comment line"]
    with pytest.raises(DeckError, match="cannot read"):
        read_inp(DATA / "missing.inp")


def _defined_and_referenced(parsed):
    """Names and node ids a deck defines, and the ones it refers to (by keyword semantics)."""
    defined = {"elset": set(), "nset": set(), "other": set()}
    refs = []   # (kind, name, where)
    nodes, elements = inp_mesh(parsed)
    elem_ids = {e[1] for rows in elements.values() for e in rows}
    for k in parsed["keywords"]:
        kw, p = k["keyword"], k["params"]
        where = f"line {k['line']} *{kw}"
        if kw == "ELEMENT" and "ELSET" in p:
            defined["elset"].add(p["ELSET"].upper())
        if kw == "ELSET":
            defined["elset"].add(p["ELSET"].upper())
            refs += [("elset", v, where) for row in k["data"] for v in row if isinstance(v, str)]
        if kw == "NSET":
            defined["nset"].add(p["NSET"].upper())
            refs += [("node", v, where) for row in k["data"] for v in row if isinstance(v, int)]
        if "NAME" in p and kw != "STEP":
            defined["other"].add(p["NAME"].upper())
        for key, kind in (("ELSET", "elset"), ("NSET", "nset"), ("TIE NSET", "nset"), ("MATERIAL", "other"),
                          ("ORIENTATION", "other"), ("BEHAVIOR", "other"), ("AMPLITUDE", "other"),
                          ("INTERACTION", "other"), ("TABLE", "other"), ("TIME POINTS", "other")):
            if key in p and kw not in ("ELEMENT", "ELSET", "NSET"):
                refs.append((kind, p[key], where))
        for key in ("REF NODE", "ROT NODE"):
            if key in p:
                refs.append(("node", int(p[key]), where))
        if kw in ("CLOAD", "BOUNDARY"):
            refs += [("node", row[0], where) for row in k["data"]]
        if kw == "CONTACT PAIR":
            refs += [("other", v, where) for v in k["data"][0]]
        if kw == "SURFACE":
            for row in k["data"]:
                if p.get("TYPE", "ELEMENT").upper() == "NODE":
                    refs.append(("nset", row[0], where))
                elif isinstance(row[0], str):
                    refs.append(("elset", row[0], where))
                else:
                    assert row[0] in elem_ids, (where, row)
        if kw in ("CONNECTOR MOTION", "DLOAD"):
            refs += [("elset", row[0], where) for row in k["data"]]
        if kw == "ORIENTATION" and "DEFINITION" in p:
            refs.append(("other", k["data"][0][0], where))
        if kw == "CONNECTOR SECTION" and len(k["data"]) > 1:
            refs.append(("other", k["data"][1][0], where))
    for rows in elements.values():
        refs += [("node", n, f"element {e}") for _, e, conn in rows for n in conn]
    return defined, refs, nodes


@pytest.mark.parametrize("dialect", ["abaqus", "calculix"])
def test_every_reference_in_the_deck_resolves(tmp_path, dialect):
    p = tmp_path / "tiny.inp"
    write_inp(tiny_model(), p, dialect=dialect)
    defined, refs, nodes = _defined_and_referenced(read_inp(p))
    assert len(refs) > 100
    for kind, name, where in refs:
        if kind == "node":
            assert name in nodes, f"{where}: node {name} not defined"
        else:
            assert str(name).upper() in defined[kind], f"{where}: {kind} {name!r} not defined"


def test_plain_prescribed_motion_is_a_boundary_condition(tmp_path):
    from kneeprep.model import model as M

    m = tiny_model()
    tib = m.bodies[1]
    m.loads += [M.Load(name="slide", kind="prescribed_translation", body="tibia", axis=np.array([0.0, -1.0, 0.0]),
                       magnitude=2.0, amplitude="ramp", steps=["load"]),
                M.Load(name="spin", kind="prescribed_rotation", body="tibia", axis=np.array([0.0, 0.0, 1.0]),
                       point=tib.com.copy(), magnitude=0.1, relative_to="femur")]
    p = tmp_path / "t.inp"
    assert write_inp(m, p) == []
    parsed = read_inp(p)
    ref = find_keywords(parsed, "NSET", nset="tibia_REF")[0]["data"][0][0]
    ref_f = find_keywords(parsed, "NSET", nset="femur_REF")[0]["data"][0][0]
    steps = [k["line"] for k in find_keywords(parsed, "STEP")] + [10 ** 9]
    per_step = []
    for a, b in zip(steps[:-1], steps[1:]):
        rows = [(k["params"].get("AMPLITUDE"), r) for k in find_keywords(parsed, "BOUNDARY")
                if a < k["line"] < b for r in k["data"]]
        per_step.append(rows)
    # settle: the femur stays encastred, the spin acts (no step restriction), the slide does not
    assert (None, [ref_f, "ENCASTRE"]) in per_step[0]
    assert ("KP_CONSTANT", [ref, 6, 6, 0.1]) in per_step[0]
    assert not any(r[1][:2] == [ref, 2] for r in per_step[0])
    # load step: the slide along -y is dof 2 with a negative value
    assert ("ramp", [ref, 2, 2, -2.0]) in per_step[1] and ("KP_CONSTANT", [ref, 6, 6, 0.1]) in per_step[1]
    assert not find_keywords(parsed, "CONNECTOR SECTION", elset="LOAD_slide")


def test_hex_face_surfaces_are_written(deck):
    p, _, parsed = deck
    h = tiny_model().hex_bodies[0]
    first = min(e[1] for e in inp_mesh(parsed)[1]["C3D8R"])
    surf = find_keywords(parsed, "SURFACE", name="medial_meniscus_S_top_face")[0]
    assert surf["data"] == [[first + int(e), f"S{int(f) + 1}"] for e, f in h.surfaces["top_face"]]
    # S2 of a C3D8 element is the face of nodes 5-8: the top of the block
    nodes, elements = inp_mesh(parsed)
    conn = dict((e[1], e[2]) for e in elements["C3D8R"])[surf["data"][0][0]]
    assert all(nodes[n][2] == h.nodes[:, 2].max() for n in conn[4:])


def test_parser_follows_include():
    parsed = read_inp(DATA / "with_include.inp")
    kws = [k["keyword"] for k in parsed["keywords"]]
    assert kws == ["HEADING", "HEADING", "NODE", "ELEMENT", "MATERIAL", "ELASTIC", "DYNAMIC", "AMPLITUDE",
                   "STEP", "STATIC", "END STEP"]
    assert len(inp_mesh(parsed)[0]) == 8


def test_solver_only_material_controls_are_noted_not_dropped(tmp_path):
    """The meniscus material's kneeprep-solver controls (bulk viscosity, hourglass stiffness) have
    no per-material equivalent in the .inp: the writer says so, in its notes and in the deck."""
    m = tiny_model()
    mat = [x for x in m.materials if x.kind == "orthotropic_fung"][0]
    plain = write_inp(m, tmp_path / "plain.inp")
    assert not any("numerical controls" in n for n in plain)
    mat.params.update(bulk_viscosity_b1=0.5, hourglass_kappa=0.5)
    p = tmp_path / "controls.inp"
    notes = write_inp(m, p)
    hit = [n for n in notes if "numerical controls" in n]
    assert len(hit) == 1 and f"materials/{mat.name}" in hit[0]
    assert "bulk_viscosity_b1 = 0.5" in hit[0] and "hourglass_kappa = 0.5" in hit[0]
    assert f"** NOT WRITTEN: {hit[0]}" in p.read_text().splitlines()
    parsed = read_inp(p)                          # the material itself is still written in full
    assert find_keywords(parsed, "ANISOTROPIC HYPERELASTIC")

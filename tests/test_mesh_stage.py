"""Tests of the mesh stage on real knee surfaces (tests/data/meshing: pyMSKT label-map surfaces
and the lenhart2015 surfaces) against the targets of issue 3.

Targets (issue 3): positive Jacobian at every corner, min scaled Jacobian >= 0.3 and >= 0.5 for
99 % of the elements, aspect ratio <= 10, boundary within mean 0.1 mm / max 0.5 mm of the target
surface, volume within 2 %.  Structures that do not reach a target yet are marked xfail(strict)
with the figure measured, so the check itself is never weakened.
"""
import json
from pathlib import Path

import numpy as np
import pytest

from kneeprep.errors import MeshError
from kneeprep.geometry.mesh_params import MeshParams
from kneeprep.geometry.mesh_stage import read_hex_body, run_mesh

DATA = Path(__file__).resolve().parent / "data" / "meshing"
FRAMES = {"pymskt": "LPS", "lenhart2015": "opensim"}
# a subset per dataset keeps the test time down; the figures of all twelve (dataset, structure)
# pairs are in docs/meshing.md (made with the same run_mesh)
STRUCTS_OF = {"pymskt": ["medial_tibial_cartilage", "medial_meniscus", "femoral_cartilage",
                         "patellar_cartilage", "lateral_tibial_cartilage"],
              "lenhart2015": ["patellar_cartilage", "lateral_meniscus", "lateral_tibial_cartilage",
                              "femoral_cartilage"]}
STRUCTS = sorted({s for v in STRUCTS_OF.values() for s in v})
CHECKS = ["positive_jacobian", "min_scaled_jacobian", "scaled_jacobian_99pct", "aspect_ratio",
          "mean_distance", "max_distance", "volume"]

# (dataset, structure) -> checks not met yet (measured on this machine, see docs/meshing.md)
KNOWN_FAILING: dict = {
    # pymskt medial tibial cartilage meets every target since the face fit (max 0.60 mm,
    # volume -3.4 % before)
    # AR 10.2 -> 9.8 (met) since the inner rim slides on its own projected face and is lifted
    # to 0.6 mm where lower (meniscus_rim_height, session 5)
    # max 0.92 -> 0.63 mm since the worst samples are refined (max_fit_iterations, session 5:
    # an edge over a 1-2 mm notch of the target's inferior-outer corner at the anterior horn);
    # every target met since the refinement may let elements cross below SJ 0.5 while the
    # 1st-percentile target holds (session 6, MAX_FIT_P1_BUDGET: max 0.63 -> 0.46 mm, p1 0.502)
    # pymskt lateral tibial cartilage meets every target since the worst samples are refined
    # (max_fit_iterations, session 5: max 0.53 -> 0.39 mm, a lip of the target under the deep
    # rim-row quads); min SJ 0.298 -> 0.314, p1 0.454 -> 0.503 since the holes are capped
    # (session 3); AR 11.5 -> 7.8, max 0.60 -> 0.53 mm since rim_follow (session 4)
    # positive Jacobians since the untangling step; template notch no longer bridged; ring
    # template since session 4 (3942 el.; AR 215, max 3.33 mm before); 2-layer 50 x 30 template
    # and the session-5 sheet changes (3160 el.; min SJ 0.000, p1 0.05, AR 72, max 3.03 mm before);
    # both faces laid out by the disk map on the target's parts since session 6
    # (closed_sheet_relayout; min SJ 0.016, p1 0.12, AR 179, max 3.34 mm before); the lateral
    # trochlear hook cut at its neck before the maps since session 7 (CLOSED_PENINSULA_RADIUS
    # 2.5 mm, optimiser AR scale 6; min SJ 0.18, p1 0.30, AR 27, max 1.35 mm before); min SJ,
    # p1 and AR met since the gradient-based optimisation follows the greedy one (session 10,
    # global_opt: min SJ 0.275 -> 0.435, p1 0.403 -> 0.508, AR 19.1 -> 10.0, max 0.74 -> 0.89 mm)
    ("pymskt", "femoral_cartilage"): {"max_distance": "max 0.89 mm"},
    # the target has 4 tunnels (genus 4); the small holes are capped since session 3 (min SJ
    # 0.013, 1st percentile 0.038, AR 74, max 2.60 mm, volume -3.6 % before); 2-layer patellar
    # template since session 5 (3 layers: min SJ 0.026, p1 0.08, AR 77, max 2.85, -2.9 %);
    # session 6: with close_tunnels the same 5 unmet (the max at the inferior notch, 5 % of the
    # volume missed at the lateral lobe; docs/meshing.md, S6-H3); session 10 (global_opt):
    # min SJ 0.007 -> 0.034, p1 0.145 -> 0.231, AR 32 -> 24, volume -4.0 -> -2.7 %; volume met
    # since the closed patellar path is the default (session 11, closed_patellar_relayout: the
    # tunnels plugged, both faces disk-mapped; min SJ 0.034 -> 0.270, p1 0.231 -> 0.390, AR 24
    # -> 10.7, max 2.87 -> 0.60 mm, volume -2.7 -> -0.6 % of the plugged target); session 12
    # (S12-V: articular threshold 0.4 on this path, boundary offset to the volume): min SJ 0.270
    # -> 0.108, p1 0.390 -> 0.296, AR 10.7 -> 21.0, max 0.60 -> 0.59 mm, volume -0.6 -> 0.0 %
    # (the same four unmet; over 12 noisy and exact rows 22 unmet instead of 23); session 13
    # (S13-A: the finish with the aspect-ratio search first, the one without it only while
    # targets are unmet): min SJ 0.108 -> 0.084, p1 0.296 -> 0.295, AR 21.0 -> 14.7, max 0.59
    # -> 0.53 mm (the same four unmet by both finishes, the first kept); AR met since the
    # morph restarts from the jittered template while targets are unmet (S13-R, restarts 2:
    # restart 2 kept, min SJ 0.084 -> 0.280, p1 0.295 -> 0.404, AR 14.7 -> 9.6, max 0.53 ->
    # 0.51 mm)
    ("pymskt", "patellar_cartilage"): {
        "min_scaled_jacobian": "min SJ 0.280", "scaled_jacobian_99pct": "1st percentile SJ 0.40",
        "max_distance": "max 0.51 mm"},
    # lenhart2015 patellar cartilage meets every target since the patellar template has 2
    # layers (session 5: rim columns 0.6 mm over 2 layers next to 2.0 mm rim cells; AR 11.3
    # with 3 layers; 17.1 before plate_relax)
    # volume met since the lateral template has straight horn legs (arc 210 deg + 10 mm legs
    # instead of a 300 deg arc; session 4, -2.1 % before; min SJ 0.27, p1 0.30, AR 12.5,
    # max 0.68 mm before); meniscus_rim_height 0.6 (session 5): min SJ 0.284 -> 0.258,
    # p1 0.313 -> 0.307, AR 17.7 -> 15.9; max 0.62 -> 0.59 mm by the worst-sample refinement;
    # session 6: min SJ 0.258 -> 0.435, AR 15.9 -> 9.9 and p1 0.307 -> 0.501 (met) with the
    # posterior horn's last 16 stations spaced evenly along the inner rim and periphery
    # (meniscus_horn_*) and the quality search after the face fit (refine_quality); the horn
    # step alone read p1 0.462 and max 0.95 mm (top-face nodes of stations 42-44 held off the
    # sloping top face); session 7: max 0.84 -> 0.52 mm with the re-spaced posterior horn
    # graded toward its cap, its columns half upright and its last 8 stations carried 0.3 of
    # the way on to the target's tip (meniscus_horn.HORN_GRADE_KEEP / UPRIGHT_KEEP_SCALE,
    # morph.MENISCUS_HORN_EXTEND; the cap's lower edge is left 0.5 mm off the tapering tip);
    # session 8: meets every target (max 0.52 -> 0.485 mm) with the columns of the last 8
    # stations fitted to the target's thickness along themselves (morph.MENISCUS_TIP_COLUMNS,
    # kneeprep.geometry.meniscus_tip: the cap's bottom edge, held below the rising underside
    # by the guarded projection, goes up with its whole column); session 9 (S9-H1): on the
    # noise-stable registration, with the caps carried 0.5 of the way to the tip and the
    # meniscus worst-sample search: max 0.485 -> 0.48 mm, AR 9.97 (also under 1e-3 mm noise)
    # lenhart2015 lateral tibial cartilage meets every target since the articular face of open
    # plates is laid out again on the sheet (plate_relax, session 5; min SJ 0.19, AR 15.8 before)
    # positive Jacobians since the disk-map placement + deep-face extension (121 inverted before);
    # session 4: the sheet's own deep surface (volume +2.5 -> -1.2 %), columns that follow their
    # top node, ring template, optimiser score and sweeps for the sheet: min SJ 0.025 -> 0.417,
    # 1st percentile 0.17 -> 0.534, AR 92 -> 30, max 1.60 -> 0.61 mm; session 5 (S5-H4): 2-layer
    # 50 x 30 template, metric re-solve of the disk map, rim spacing by the template's arc
    # length and smoothed, face rows that see the rim in the smoothing, covered columns ending
    # on the bone: min SJ 0.503, p1 0.569, AR 30 -> 16.7, max 0.61 -> 0.41 mm (met), -1.1 %;
    # every target met since session 7 (S7-H2): the thin rim peeled to 0.57 mm columns, the
    # trimmed boundary's notches and ears removed, inner thin spots kept, rim gaps capped, the
    # rim band weighted in the metric re-solve, optimiser AR scale 4.5: AR 16.7 -> 9.9, -1.85 %
}


@pytest.fixture(scope="module", params=list(FRAMES))
def built(request, tmp_path_factory):
    ds = request.param
    out = tmp_path_factory.mktemp(ds) / "mesh"
    import warnings
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = run_mesh(DATA / ds, STRUCTS_OF[ds], MeshParams(frame=FRAMES[ds]), out)
    # every unmet target is also warned, and only those (since session 8 every lenhart2015
    # mesh of STRUCTS_OF meets every target, so "some warning" could no longer be asked for)
    msgs = [str(w.message) for w in caught if issubclass(w.category, UserWarning)]
    rep = json.loads(Path(res["quality"]).read_text())["structures"]
    for s, r in rep.items():
        for k, ok in r["checks"].items():
            if k == "positive_jacobian":
                hit = any(m.startswith(f"{s}: ") and "INVERTED" in m for m in msgs)
            else:
                hit = f"{s}: quality/fit target '{k}' not met" in msgs
            assert hit == (not ok), (s, k, ok)
    return ds, out, res


@pytest.mark.slow
def test_outputs_and_hex_body(built):
    ds, out, res = built
    q = json.loads((out / "mesh_quality.json").read_text())
    assert set(q["structures"]) == set(STRUCTS_OF[ds])
    import meshio
    for s in STRUCTS_OF[ds]:
        m = meshio.read(out / f"{s}.vtu")
        cd = {k: v[0] for k, v in m.cell_data.items()}
        n_el = len(m.get_cells_type("hexahedron"))
        assert cd["element_axes"].shape == (n_el, 9) and cd["fiber"].shape == (n_el, 3)
        assert "scaled_jacobian" in cd and "aspect_ratio" in cd and "volume" in cd
        hb = read_hex_body(out / f"{s}.vtu", s, "mat")
        assert hb.elements.shape == (n_el, 8)
        assert np.allclose(np.linalg.det(hb.element_axes), 1.0, atol=1e-6)
        need = (["superior", "inferior", "periphery", "anterior_horn", "posterior_horn"]
                if "meniscus" in s else ["articular", "deep", "side"])
        for k in need:
            assert len(hb.node_sets[k]) > 0
        # set masks agree with the report's element count
        assert q["structures"][s]["quality"]["n_elements"] == n_el
    if ds == "pymskt":  # meniscus fibres follow the arc: parallel to the line joining
        # consecutive element centres along the circumferential grid index (template order)
        from kneeprep.geometry.templates import load_template
        tp = load_template("medial_meniscus").params
        hb = read_hex_body(out / "medial_meniscus.vtu", "mm", "m")
        c = hb.nodes[hb.elements].mean(1).reshape(tp["n_height"], tp["n_radial"], tp["n_circ"], 3)
        tan = np.gradient(c, axis=2).reshape(-1, 3)
        tan /= np.linalg.norm(tan, axis=1, keepdims=True)
        assert np.median(np.abs((hb.element_axes[:, 2] * tan).sum(1))) > 0.98


@pytest.mark.slow
@pytest.mark.parametrize("structure", STRUCTS)
@pytest.mark.parametrize("check", CHECKS)
def test_issue_targets(built, structure, check, request):
    ds, out, res = built
    if structure not in STRUCTS_OF[ds]:
        pytest.skip(f"{structure} is not in the {ds} test subset")
    failing = KNOWN_FAILING.get((ds, structure), {})
    if check in failing:
        request.applymarker(pytest.mark.xfail(strict=True, reason=f"measured {failing[check]}"))
    rep = json.loads((out / "mesh_quality.json").read_text())["structures"][structure]
    assert rep["checks"][check], (rep["quality"], rep["distance_mm"], rep["volume_error"])


@pytest.mark.slow
def test_restarts_run_only_while_targets_are_unmet(built):
    """A mesh that meets every target ran once (report restarts None); one that does not was
    run again from the jittered template (params.restarts = 2, S13-R) and the kept run misses
    no more targets than the first.  pyMSKT's patellar cartilage: the first run misses 4
    targets, a restart fewer, and that restart is kept."""
    ds, out, res = built
    rep = json.loads((out / "mesh_quality.json").read_text())["structures"]
    for s, r in rep.items():
        rs = r["restarts"]
        if rs is None:
            assert r["all_checks_pass"], s
            continue
        runs = rs["runs"]
        assert runs[0]["unmet"] and [x["seed"] for x in runs] == [None, *range(1, len(runs))], s
        assert len(runs) == 3 or not runs[-1]["unmet"], s
        kept = runs[rs["kept"]]["unmet"]
        assert kept == [k for k, ok in r["checks"].items() if not ok], s
        assert all(len(kept) <= len(x["unmet"]) for x in runs if "unmet" in x), s
    if ds == "pymskt":
        rs = rep["patellar_cartilage"]["restarts"]
        assert rs["kept"] > 0 and len(rs["runs"][rs["kept"]]["unmet"]) < len(
            rs["runs"][0]["unmet"]) == 4


def test_missing_surface(tmp_path):
    with pytest.raises(MeshError, match="missing surface"):
        run_mesh(tmp_path, ["medial_meniscus"], MeshParams(), tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_unknown_structure(tmp_path):
    with pytest.raises(MeshError, match="unknown structure"):
        run_mesh(DATA / "pymskt", ["tibia"], MeshParams(), tmp_path / "out")


def _dented_plate(src: Path) -> Path:
    """src/medial_tibial_cartilage.stl: the template plate's boundary with its articular face
    dented 4 mm deep over a 5 mm radius (through the 2.5 mm plate)."""
    import trimesh

    from kneeprep.geometry.templates import face_nodes, load_template
    t = load_template("medial_tibial_cartilage")
    q = np.concatenate([face_nodes(t.elements, t.surfaces[p]) for p in t.face_parts])
    f = np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]])
    used, inv = np.unique(f, return_inverse=True)
    v = t.nodes[used].copy(); f = inv.reshape(-1, 3)
    art = np.zeros(len(t.nodes), bool); art[t.node_sets["articular"]] = True
    r = np.linalg.norm(v[:, [0, 2]], axis=1)
    m = art[used] & (r < 5.0)
    v[m, 1] -= 4.0 * (1 - r[m] / 5.0)
    src.mkdir()
    trimesh.Trimesh(v, f, process=False).export(src / "medial_tibial_cartilage.stl")
    return src


def test_developer_switches_are_recorded(tmp_path, monkeypatch):
    """mesh_quality.json records the morph's module switches as they were for the run (a switch
    changed in a session shows up there, so a mesh says which algorithm variant made it)."""
    from kneeprep.geometry import morph
    from kneeprep.geometry.mesh_stage import developer_switches
    monkeypatch.setattr(morph, "SHEET_RIM_BLEND", 0.25)   # a sheet switch: no effect on plates
    src = _dented_plate(tmp_path / "surf")
    p = MeshParams(frame="opensim", untangle_iterations=0, optimize_iterations=0,
                   smooth_iterations=0, max_fit_rms=0.5)
    with pytest.warns(UserWarning):
        res = run_mesh(src, ["medial_tibial_cartilage"], p, tmp_path / "mesh")
    rec = json.loads(Path(res["quality"]).read_text())["developer_switches"]
    assert rec == developer_switches() and rec["morph.SHEET_RIM_BLEND"] == 0.25
    assert rec["morph.SHEET_DEEP_SNAP"] is True and rec["plate_relax.METRIC_MIN_STRETCH"] == 1.5
    assert rec["face_fit_max.MAX_FIT_FROM"] == 0.8


def test_inverted_elements_are_reported(tmp_path):
    """A target the mesh cannot follow without inverting (the articular face dented 4 mm deep
    through a 2.5 mm plate) with untangling / smoothing / optimisation switched off: the mesh is
    written, and the inverted elements are said in a warning, in mesh_quality.json and in the
    VTU's cell data."""
    import meshio
    src = _dented_plate(tmp_path / "surf")
    p = MeshParams(frame="opensim", untangle_iterations=0, optimize_iterations=0,
                   smooth_iterations=0, max_fit_rms=0.5)
    with pytest.warns(UserWarning, match="INVERTED"):
        res = run_mesh(src, ["medial_tibial_cartilage"], p, tmp_path / "mesh")
    s = res["summary"]["medial_tibial_cartilage"]
    assert s["n_inverted"] > 0 and not s["all_checks_pass"]
    rep = json.loads(Path(res["quality"]).read_text())["structures"]["medial_tibial_cartilage"]
    assert rep["checks"]["positive_jacobian"] is False
    mesh = meshio.read(tmp_path / "mesh" / "medial_tibial_cartilage.vtu")
    assert (mesh.cell_data["jacobian"][0] <= 0).sum() == s["n_inverted"]


@pytest.mark.slow
def test_sample_knee_patellar_cartilage_has_no_inverted_element(tmp_path):
    """The sample knee's patellar cartilage (tests/data/meshing/sample_knee: a genus-6 closed
    surface from the bundled sample build) used to keep one inverted element: an element at a
    rim column leaning along a slanted side wall, which the untangling could not fix while the
    rim nodes stayed on their rim line.  Now every corner Jacobian is positive; the last
    untangling round relaxed the rim nodes of the element, and the small holes were capped.
    That element came with the 3-layer patellar template (sessions 1-4), which is rebuilt here
    so the last round stays tested; the shipped 2-layer template (session 5) has no inverted
    element left after the first untangling pass on this target."""
    from kneeprep.geometry import templates as T
    gen = json.loads((Path(__file__).resolve().parents[1] / "templates"
                      / "template_params.json").read_text())["templates"]["patellar_cartilage"]
    gen = {k: v for k, v in gen.items() if k != "kind"}
    tdir = tmp_path / "templates3"; tdir.mkdir()
    T.write_template(T.plate_template("patellar_cartilage", **{**gen, "n_layers": 3}),
                     tdir / "patellar_cartilage.vtu")
    for tpl_dir in (tdir, None):
        out = tmp_path / ("mesh3" if tpl_dir else "mesh")
        with pytest.warns(UserWarning, match="hole"):
            # the sliding fit (closed_patellar_relayout off) is the path whose last untangling
            # round this tests; the shipped template runs the default closed patellar path
            res = run_mesh(DATA / "sample_knee", ["patellar_cartilage"],
                           MeshParams(frame="LPS", templates_dir=tpl_dir and str(tpl_dir),
                                      closed_patellar_relayout=not tpl_dir), out)
        rep = json.loads(Path(res["quality"]).read_text())["structures"]["patellar_cartilage"]
        q = rep["quality"]
        assert q["n_inverted"] == 0 and rep["checks"]["positive_jacobian"]
        if tpl_dir:
            assert q["untangle"]["n_inverted_final_pass_before"] >= 1
            assert q["untangle"]["rim_nodes_relaxed"] >= 1
        assert sum(rep["holes_capped"].values()) >= 1
        assert not any("INVERTED" in w for w in rep["warnings"])

"""post stage + report on a synthetic build: files, envelopes, HTML numbers == CSV, images load in Chromium."""
import csv
import html.parser
import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from kneeprep.post import laxity
from kneeprep.post.report import write_report
from kneeprep.post.stage import run_post, run_report
from kneeprep.post.tables import read_csv
from test_post_tables import DATA, make_case

FLEX_STEPS = (0.0, 15.0, 30.0, 45.0, 60.0)
CYCLE = np.array([0, 0.5, 1, 0.5, 0, -0.5, -1, -0.5, 0])


def _laxity_inputs(compliance_ant):
    """AP laxity test: at each flexion a +-80 N cycle; anterior = base + c * load (c in mm/N, posterior 0.03)."""
    flex = np.repeat(FLEX_STEPS, len(CYCLE))
    load = np.tile(80.0 * CYCLE, len(FLEX_STEPS))
    base = 1.0 - 0.02 * flex
    c = np.where(load > 0, compliance_ant, 0.03)
    return flex, base + c * load, load


def make_build(root: Path, side="right"):
    """Two conditions x two cases, post-processed by run_post; plus the earlier stages' JSON reports."""
    for cond, acl, comp in (("intact", True, 0.05), ("acl_deficient", False, 0.12)):
        m, r, _ = make_case(side, n=46, acl=acl, anterior_per_deg=-0.02 if acl else 0.01)
        run_post(m, r, root / cond / "passive_flexion", side)
        flex, ant, load = _laxity_inputs(comp)
        m, r, _ = make_case(side, acl=acl, flex=flex, anterior=ant, ant_load=load, ie_load=np.zeros_like(load))
        run_post(m, r, root / cond / "laxity_ap", side)
    (root / "surfaces").mkdir()
    (root / "surfaces" / "surface_report.json").write_text(json.dumps({"structures": {
        "femur": {"area_mm2": 12345.678, "volume_mm3": 99999.1, "watertight": True, "n_faces": 5000},
        "tibia": {"area_mm2": 11000.0, "volume_mm3": 88888.8, "watertight": True, "n_faces": 4800}}}))
    # mesh quality in the mesh stage's format: kneeprep.geometry.quality.summarize per structure
    from kneeprep.geometry.quality import hex_quality, summarize
    g = np.stack(np.meshgrid(*[np.arange(3.0)] * 3, indexing="ij"), -1).reshape(-1, 3)
    idx = lambda i, j, k: i * 9 + j * 3 + k  # noqa: E731
    el = np.array([[idx(i, j, k), idx(i + 1, j, k), idx(i + 1, j + 1, k), idx(i, j + 1, k), idx(i, j, k + 1),
                    idx(i + 1, j, k + 1), idx(i + 1, j + 1, k + 1), idx(i, j + 1, k + 1)]
                   for i in range(2) for j in range(2) for k in range(2)])
    g2 = g * [1.0, 1.5, 0.7]
    (root / "mesh").mkdir()
    (root / "mesh" / "mesh_quality.json").write_text(json.dumps({"structures": {
        "medial_meniscus": summarize(hex_quality(g, el)), "lateral_meniscus": summarize(hex_quality(g2, el))}}))
    (root / "manifest.json").write_text(json.dumps({"specimen": {"id": "synthetic", "side": side},
                                                    "stages": {"post": {"status": "ok", "seconds": 0.1}}}))
    return root


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    root = make_build(tmp_path_factory.mktemp("build"))
    rep = run_report(root, root / "report", measured={"dynamic MRI passive": _measured(root)})
    return root, rep


def _measured(root):
    from kneeprep.post.tables import sto_kinematics, write_csv
    return write_csv(root / "measured.csv", sto_kinematics(DATA / "passive_body_transformations.sto"))


def test_post_stage_outputs(report):
    root, _ = report
    d = root / "intact" / "passive_flexion"
    kin = read_csv(d / "kinematics.csv")
    assert list(kin)[:7] == ["time_s", "tf_flexion_deg", "tf_valgus_deg", "tf_external_deg", "tf_lateral_mm",
                             "tf_anterior_mm", "tf_superior_mm"]
    f = read_csv(d / "forces.csv", required=("time_s", "lig_tensile_N", "tf_medial_cop_lateral_mm"), allow_nan=True)
    assert len(f["time_s"]) == 46
    s = json.loads((d / "post_summary.json").read_text())
    assert s["frames"] == 46 and s["translation"] == "floating"
    assert s["ranges"]["tf_flexion_deg"] == pytest.approx([0.0, 90.0], abs=1e-9)
    assert "ACLam_N" not in read_csv(root / "acl_deficient" / "passive_flexion" / "kinematics.csv")


def test_laxity_envelope_analytic(report):
    root, _ = report
    for cond, comp in (("intact", 0.05), ("acl_deficient", 0.12)):
        env = laxity.laxity_envelope(read_csv(root / cond / "laxity_ap" / "kinematics.csv"), "ap")
        np.testing.assert_allclose(env["flexion_deg"], FLEX_STEPS)
        np.testing.assert_allclose(env["disp_pos"] - env["disp_zero"], comp * 80, atol=1e-9)
        np.testing.assert_allclose(env["disp_zero"] - env["disp_neg"], 0.03 * 80, atol=1e-9)
        np.testing.assert_allclose(env["total"], (comp + 0.03) * 80, atol=1e-9)
    # the deficient knee's envelope is reported beside the intact one in the report table
    rows = list(csv.reader(open(root / "report" / "laxity_envelopes.csv")))
    assert rows[0][:3] == ["condition", "dof", "flexion_deg"]
    tot = {(r[0], float(r[2])): float(r[-1]) for r in rows[1:] if r[1] == "ap"}
    assert tot[("intact", 30.0)] == pytest.approx(6.4) and tot[("acl_deficient", 30.0)] == pytest.approx(12.0)


def test_literature_table_bundled():
    rows = laxity.read_literature()
    kinds = {(r["dof"], r["kind"], r["flexion_deg"]): r["value"] for r in rows}
    assert kinds[("ap", "total", 20.0)] == 5.5          # Markolf 1978, mean total AP laxity at 20 deg
    assert kinds[("ie", "internal", 30.0)] == 12.1      # Komzak 2013
    assert kinds[("vv", "total", 0.0)] == 6.7


class _Tables(html.parser.HTMLParser):
    def __init__(self):
        super().__init__()
        self.tables, self.imgs, self._t, self._cell = {}, [], None, None

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "table":
            self._t = self.tables.setdefault(a.get("id", f"t{len(self.tables)}"), [])
        elif tag == "tr" and self._t is not None:
            self._t.append([])
        elif tag in ("td", "th") and self._t is not None:
            self._cell = ""
        elif tag == "img":
            self.imgs.append(a["src"])

    def handle_data(self, data):
        if self._cell is not None:
            self._cell += data

    def handle_endtag(self, tag):
        if tag in ("td", "th") and self._cell is not None:
            self._t[-1].append(self._cell)
            self._cell = None
        elif tag == "table":
            self._t = None


def test_html_numbers_equal_csv(report):
    root, rep = report
    out = root / "report"
    p = _Tables()
    p.feed((out / "index.html").read_text())
    for tid, fname in (("summary", "summary.csv"), ("laxity", "laxity_envelopes.csv"), ("literature", "literature.csv"),
                       ("surface_report", "surfaces.csv"), ("mesh_quality", "mesh_quality.csv")):
        rows = list(csv.reader(open(out / fname)))
        assert p.tables[tid] == rows, tid
    # and the summary numbers are those of the case tables (rounded to the report's 2 decimals)
    kin = read_csv(root / "acl_deficient" / "passive_flexion" / "kinematics.csv")
    hdr, *rows = p.tables["summary"]
    row = next(r for r in rows if r[:2] == ["acl_deficient", "passive_flexion"])
    rec = dict(zip(hdr, row))
    assert float(rec["anterior_max_mm"]) == pytest.approx(kin["tf_anterior_mm"].max(), abs=0.005)
    assert float(rec["quadriceps_max_N"]) == pytest.approx(kin["quadriceps_N"].max(), abs=0.005)
    sep = np.abs(kin["tf_superior_mm"] - kin["tf_superior_mm"][0]).max()
    assert float(rec["separation_max_mm"]) == pytest.approx(sep, abs=0.005)
    assert rec["subluxed"] == ("yes" if sep > 10.0 else "no")
    assert float(dict(zip(p.tables["surface_report"][0], p.tables["surface_report"][1]))["area_mm2"]) == 12345.68
    # every figure referenced exists and is a PNG
    assert p.imgs and sorted(p.imgs) == sorted(rep["figures"])
    for src in p.imgs:
        assert (out / src).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    expected = {"fig_passive_flexion_tf_kinematics.png", "fig_passive_flexion_pf_kinematics.png",
                "fig_passive_flexion_ligaments.png", "fig_passive_flexion_contact.png",
                "fig_passive_flexion_quadriceps.png", "fig_laxity.png", "fig_measured_dynamic_MRI_passive.png"}
    assert expected <= set(p.imgs)


def _chromium():
    for name in ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable"):
        if shutil.which(name):
            return shutil.which(name)
    return None


@pytest.mark.slow
def test_report_images_load_in_headless_chromium(report, tmp_path):
    exe = _chromium()
    if exe is None:
        pytest.skip("no chromium/google-chrome on PATH (apt-get install -y chromium) for the headless check")
    root, rep = report
    out = root / "report"
    # a copy of the page (same folder, so the relative image paths are the report's own) that, once loaded,
    # lists every image's load state in the DOM for --dump-dom
    probe = out / "_probe.html"
    script = ("<script>window.addEventListener('load', function () {var r = [];"
              "document.querySelectorAll('img').forEach(function (i) {"
              "r.push(i.getAttribute('src') + '=' + (i.complete && i.naturalWidth > 0 ? 'ok' : 'broken') + ':'"
              " + i.naturalWidth);});"
              "var p = document.createElement('pre'); p.id = 'probe'; p.textContent = 'PROBE[' + r.join(';') + ']';"
              "document.body.appendChild(p);});</script>")
    probe.write_text((out / "index.html").read_text().replace("</body>", script + "</body>"))
    try:
        cmd = [exe, "--headless", "--no-sandbox", "--disable-gpu", "--allow-file-access-from-files",
               f"--user-data-dir={tmp_path / 'profile'}", "--virtual-time-budget=10000", "--dump-dom",
               probe.as_uri()]
        dom = subprocess.run(cmd, capture_output=True, text=True, timeout=90).stdout
    finally:
        probe.unlink()
    assert '<pre id="probe">' in dom, "chromium did not run the page's load handler"
    entries = dom.split('<pre id="probe">', 1)[1].split("PROBE[", 1)[1].split("]", 1)[0].split(";")
    states = dict(e.split("=", 1) for e in entries)
    assert sorted(states) == sorted(rep["figures"])
    broken = [s for s, v in states.items() if not v.startswith("ok")]
    assert not broken, f"images that did not load: {broken}"
    assert all(int(v.split(":")[1]) > 300 for v in states.values())


def test_write_report_errors(tmp_path):
    from kneeprep.errors import KneeprepError
    with pytest.raises(KneeprepError, match="no case results"):
        write_report(tmp_path, tmp_path / "r")
    with pytest.raises(KneeprepError, match="build directory not found"):
        write_report(tmp_path / "nope", tmp_path / "r")


def test_run_post_from_deck_and_results_files(tmp_path):
    """run_post on real files: the native deck writer (formats) and the solver's results writer."""
    results_io = pytest.importorskip("kneeprep.solver.results_io", reason="solver results_io not in this tree yet")
    from kneeprep.formats.native import write_kdeck
    m, r, truth = make_case("left", n=12)
    write_kdeck(m, tmp_path / "case.kdeck")
    results_io.write_results(r, tmp_path / "results.h5")
    s = run_post(tmp_path / "case.kdeck", tmp_path / "results.h5", tmp_path / "out", "left")
    kin = read_csv(tmp_path / "out" / "kinematics.csv")
    for k in ("tf_flexion_deg", "tf_valgus_deg", "tf_external_deg", "tf_lateral_mm", "pf_lateral_tilt_deg"):
        np.testing.assert_allclose(kin[k], truth[k], atol=1e-9, err_msg=k)
    assert s["inputs"]["results"][0].endswith("results.h5") and len(s["inputs"]["kdeck"][1]) == 64
    assert set(s["plateau_outline"]) == {"medial_tibial_cartilage", "lateral_tibial_cartilage"}
    med = np.asarray(s["plateau_outline"]["medial_tibial_cartilage"])
    assert med[:, 0].max() < 0 < np.asarray(s["plateau_outline"]["lateral_tibial_cartilage"])[:, 0].min()
    from kneeprep.errors import KneeprepError
    with pytest.raises(KneeprepError, match="solver results not found"):
        run_post(tmp_path / "case.kdeck", tmp_path / "none.h5", tmp_path / "out2", "left")


def test_x_axis_choice():
    from kneeprep.post.report import _xaxis, case_kind
    t = np.linspace(0.0, 2.0, 21)
    fl = np.r_[np.zeros(5), np.linspace(0.0, 60.0, 16)]
    kin = {"time_s": t, "tf_flexion_deg": fl}
    x, lab = _xaxis("passive_flexion", kin)
    assert lab.startswith("Tibiofemoral flexion") and np.isnan(x[:5]).all() and x[5] == 0.0 and x[-1] == 60.0
    x, lab = _xaxis("walk", kin, "gait")
    assert lab == "Gait cycle (%)" and x[0] == 0.0 and x[-1] == 100.0
    x, lab = _xaxis("laxity_ap_30deg", kin, case_kind("laxity_ap_30deg"))
    assert lab == "Time (s)"
    assert case_kind("x", {"summary": {"case_kind": "dynamic_mri"}}) == "dynamic_mri"


def test_condition_colours_fixed_and_sweeps_sequential():
    from kneeprep.post.report import condition_colours
    c = condition_colours(["pcl_residual_0.9", "pcl_residual_0.15", "intact", "pcl_residual_0.2", "acl_deficient"])
    assert list(c) == ["intact", "acl_deficient", "pcl_residual_0.15", "pcl_residual_0.2", "pcl_residual_0.9"]
    assert c["intact"] == "#1f3b73" and c["acl_deficient"] == "#c0392b"
    assert condition_colours(["acl_deficient", "intact"]) == {"intact": "#1f3b73", "acl_deficient": "#c0392b"}
    assert len(set(c.values())) == 5


def test_report_on_real_solver_outputs(tmp_path):
    """The report on real kneeprep outputs (tests/data/post/lenhart_build): all figures, tables == CSV."""
    src = DATA / "lenhart_build"
    build = tmp_path / "build"
    shutil.copytree(src, build)
    rep = write_report(build, build / "report")
    expected = {f"fig_{c}_{k}.png" for c in ("passive_flexion", "laxity_ap")
                for k in ("tf_kinematics", "pf_kinematics", "ligaments", "contact")} | {"fig_laxity.png"}
    assert expected <= set(rep["figures"])
    p = _Tables()
    p.feed((build / "report" / "index.html").read_text())
    for tid, fname in (("summary", "summary.csv"), ("laxity", "laxity_envelopes.csv")):
        assert p.tables[tid] == list(csv.reader(open(build / "report" / fname))), tid
    env = {r[0]: r for r in p.tables["laxity"][1:]}
    assert set(env) == {"intact", "acl_deficient"} and all(r[1] == "ap" and r[2] == "30.00" for r in env.values())


def test_measured_trial_overlaid_on_its_case(tmp_path):
    root = make_build(tmp_path / "b")
    from kneeprep.post.tables import sto_kinematics
    meas = sto_kinematics(DATA / "passive_body_transformations.sto")
    rep = write_report(root, tmp_path / "r", measured={"passive_flexion": meas, "other trial": meas})
    assert "fig_measured_passive_flexion.png" not in rep["figures"]      # overlaid on the case's figure
    assert "fig_measured_other_trial.png" in rep["figures"]


def test_mesh_quality_table_of_the_mesh_stage(tmp_path):
    """The report's mesh table from a real mesh_quality.json (the mesh stage on the lenhart2015
    medial meniscus) carries the figures the issue-3 targets are judged on, as in the JSON; and
    from a hand-made entry, the targets not met and a repaired (plugged) target."""
    from kneeprep.geometry.mesh_params import MeshParams
    from kneeprep.geometry.mesh_stage import run_mesh
    from kneeprep.post.report import MESH_TABLE_HEADER, _mesh_quality_table
    root = Path(__file__).resolve().parents[1]
    res = run_mesh(root / "tests" / "data" / "meshing" / "lenhart2015", ["medial_meniscus"],
                   MeshParams(frame="opensim", workers=1), tmp_path / "mesh")
    doc = json.loads(Path(res["quality"]).read_text())
    hdr, rows = _mesh_quality_table(doc)
    assert hdr == MESH_TABLE_HEADER and len(rows) == 1
    r = dict(zip(hdr, rows[0]))
    st = doc["structures"]["medial_meniscus"]
    q = st["quality"]
    assert r["structure"] == "medial_meniscus" and int(r["elements"]) == q["n_elements"]
    assert int(r["inverted"]) == q["n_inverted"] == 0
    assert float(r["sj_min"]) == pytest.approx(q["scaled_jacobian_min"], abs=5e-4)
    assert float(r["sj_p1"]) == pytest.approx(q["scaled_jacobian_p1"], abs=5e-4)
    assert float(r["ar_max"]) == pytest.approx(q["aspect_ratio_max"], abs=0.05)
    d = st["distance_mm"]["mesh_to_target"]
    assert float(r["distance_max_mm"]) == pytest.approx(d["max"], abs=5e-4)
    assert float(r["distance_mean_mm"]) == pytest.approx(d["mean"], abs=5e-4)
    assert float(r["volume_error_pct"]) == pytest.approx(100 * st["volume_error"], abs=5e-3)
    failed = [k for k, ok in st["checks"].items() if not ok]
    assert r["targets_not_met"] == (" ".join(failed) if failed else "-")
    assert r["target_repaired"] == "no"
    # a hand-made entry: two targets missed, tunnels plugged (+9 % of the original volume)
    fake = {"structures": {"patellar_cartilage": {
        "quality": {"n_elements": 10, "n_inverted": 0, "scaled_jacobian_min": 0.1234,
                    "scaled_jacobian_p1": 0.4, "aspect_ratio_max": 24.18},
        "distance_mm": {"mesh_to_target": {"mean": 0.05, "max": 0.4982}},
        "volume_error": -0.0199, "target_repair": {"volume_added_fraction": 0.0899},
        "checks": {"positive_jacobian": True, "min_scaled_jacobian": False,
                   "aspect_ratio": False, "volume": True}}}}
    _, (row,) = _mesh_quality_table(fake)
    assert row == ["patellar_cartilage", "10", "0", "0.123", "0.400", "24.2", "0.050", "0.498",
                   "-1.99", "min_scaled_jacobian aspect_ratio", "+9.0 % plugged"]
    # not the mesh stage's format (the summaries of the report fixture): None, generic table
    assert _mesh_quality_table({"structures": {"a": {"scaled_jacobian": {"min": 1.0}}}}) is None

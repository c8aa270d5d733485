"""Cached staged build: skipping, re-running on change, atomic failure."""
import json
from pathlib import Path

import pytest

from kneeprep.layout import Layout
from kneeprep.specimen import load_specimen
from kneeprep.stages import Stage, StageError, build, read_manifest


@pytest.fixture
def spec(tmp_path):
    (tmp_path / "femur.stl").write_text("solid a\nendsolid a\n")
    p = tmp_path / "specimen.yaml"
    p.write_text("specimen: {id: k1, side: right}\nstructures: [femur]\nsurfaces: {files: {femur: femur.stl}}\n")
    return load_specimen(p)


def _defs(calls, fail=False):
    def run(spec, layout, out):
        calls.append("surfaces")
        (out / "femur.txt").write_text(Path(spec.data.surfaces.files["femur"]).read_text())
        if fail:
            raise RuntimeError("boom")
        return {"n": 1}
    st = Stage("surfaces", lambda s: True, lambda s, L: [s.data.surfaces.files["femur"]],
               lambda s: {"scale": s.data.surfaces.scale}, run,
               lambda s, L: [L.surfaces / "femur.txt"])
    return {"surfaces": st}


def test_second_build_skips_then_reruns_on_input_change(spec, tmp_path):
    calls = []
    out = tmp_path / "out"
    assert build(spec, out, progress=False, stage_defs=_defs(calls)) == {"surfaces": "ran"}
    assert build(spec, out, progress=False, stage_defs=_defs(calls)) == {"surfaces": "skipped"}
    assert calls == ["surfaces"]
    man = read_manifest(Layout.of(out))
    rec = man["stages"]["surfaces"]
    assert rec["status"] == "ok" and rec["seconds"] >= 0 and rec["kneeprep_version"]
    (tmp_path / "femur.stl").write_text("solid b\nendsolid b\n")
    assert build(spec, out, progress=False, stage_defs=_defs(calls)) == {"surfaces": "ran"}
    assert (out / "surfaces" / "femur.txt").read_text().startswith("solid b")
    # --force re-runs
    assert build(spec, out, progress=False, force=True, stage_defs=_defs(calls)) == {"surfaces": "ran"}
    assert len(calls) == 3


def test_failed_stage_keeps_previous_results(spec, tmp_path):
    out = tmp_path / "out"
    build(spec, out, progress=False, stage_defs=_defs([]))
    before = (out / "surfaces" / "femur.txt").read_text()
    (tmp_path / "femur.stl").write_text("solid c\nendsolid c\n")
    with pytest.raises(StageError) as e:
        build(spec, out, progress=False, stage_defs=_defs([], fail=True))
    assert "stage 'surfaces' failed: boom" in str(e.value)
    assert (out / "surfaces" / "femur.txt").read_text() == before
    assert not [p for p in out.iterdir() if p.name.startswith(".")], "staging folders left behind"
    rec = json.loads((out / "manifest.json").read_text())["stages"]["surfaces"]
    assert rec["status"] == "failed" and "boom" in rec["error"]
    # a failed record is never considered up to date
    (tmp_path / "femur.stl").write_text(before)
    assert build(spec, out, progress=False, stage_defs=_defs([]))["surfaces"] == "ran"


def test_until_unknown_stage(spec, tmp_path):
    from kneeprep.errors import KneeprepError
    with pytest.raises(KneeprepError, match="unknown stage"):
        build(spec, tmp_path / "o", until="nonsense", progress=False)


@pytest.mark.parametrize("progress", [False, True])
def test_quiet_build_reaches_work_inside_stages(spec, tmp_path, progress):
    """build(progress=False) (``kneeprep build --quiet``) must silence the solver's own bar too:
    the stage body sees the setting through stages.SHOW_PROGRESS, restored after the build."""
    from kneeprep.stages import SHOW_PROGRESS
    seen = []
    defs = _defs([])
    st = defs["surfaces"]
    inner = st.run

    def run(s, layout, out):
        seen.append(SHOW_PROGRESS.get())
        return inner(s, layout, out)
    defs["surfaces"] = Stage(st.name, st.applies, st.inputs, st.params, run, st.outputs)
    build(spec, tmp_path / "o", progress=progress, stage_defs=defs)
    assert seen == [progress]
    assert SHOW_PROGRESS.get() is True

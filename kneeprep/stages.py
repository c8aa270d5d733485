"""Stages as functions from files to files, and the cached build that runs them.

Each stage reads files written by earlier stages (or the specimen's inputs)
and writes its own directory.  :func:`build` runs them in order and skips a
stage whose input content hashes and parameters equal those recorded in
``OUT/manifest.json`` by its last successful run (and whose outputs still
exist).  A whole-specimen stage writes into a staging folder that replaces its
directory only when it succeeded, so a failed stage leaves the previous results
intact; per-case files are each written atomically.
"""
from __future__ import annotations

import contextvars
import hashlib
import json
import shutil
import tempfile
import time
import traceback
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable

from . import __version__
from .errors import KneeprepError
from .io_util import file_hash, write_json_atomic
from .layout import PER_CASE_STAGES, STAGES, Layout
from .specimen import Specimen

# Whether long work inside a stage (the solver's increments) may draw its own progress bar; set by
# build(progress=...) so that ``kneeprep build --quiet`` silences every bar, not only the stage bar.
SHOW_PROGRESS: contextvars.ContextVar[bool] = contextvars.ContextVar("kneeprep_show_progress", default=True)


class StageError(KneeprepError):
    """A stage failed; names the stage and the cause."""

    def __init__(self, stage: str, cause: BaseException):
        self.stage = stage
        self.cause = cause
        super().__init__(f"stage '{stage}' failed: {cause}")


@dataclass(frozen=True)
class Stage:
    name: str
    applies: Callable[[Specimen], bool]
    inputs: Callable[[Specimen, Layout], list[Path]]
    params: Callable[[Specimen], dict]
    run: Callable[[Specimen, Layout, Path], dict]
    outputs: Callable[[Specimen, Layout], list[Path]]
    description: str = ""


# ---------------------------------------------------------------------------
# manifest
def read_manifest(layout: Layout) -> dict:
    if layout.manifest.exists():
        try:
            return json.loads(layout.manifest.read_text())
        except json.JSONDecodeError:
            return {}
    return {}


def _params_hash(params: dict) -> str:
    return hashlib.sha256(json.dumps(params, sort_keys=True, default=str).encode()).hexdigest()


def _input_hashes(paths: list[Path]) -> dict[str, str]:
    out = {}
    for p in paths:
        p = Path(p)
        out[str(p)] = file_hash(p) if p.exists() else "missing"
    return out


def is_up_to_date(stage: Stage, spec: Specimen, layout: Layout, manifest: dict) -> bool:
    rec = manifest.get("stages", {}).get(stage.name)
    if not rec or rec.get("status") != "ok":
        return False
    if rec.get("params_hash") != _params_hash(stage.params(spec)):
        return False
    if rec.get("kneeprep_version") != __version__:
        return False
    if rec.get("inputs") != _input_hashes(stage.inputs(spec, layout)):
        return False
    return all(Path(p).exists() for p in stage.outputs(spec, layout))


def run_stage(stage: Stage, spec: Specimen, layout: Layout) -> dict:
    """Run one stage now (no cache check); record it in the manifest."""
    layout.root.mkdir(parents=True, exist_ok=True)
    started = datetime.now(timezone.utc).isoformat(timespec="seconds")
    t0 = time.perf_counter()
    inputs = _input_hashes(stage.inputs(spec, layout))
    missing = [p for p, h in inputs.items() if h == "missing"]
    rec = {"status": "failed", "started": started, "kneeprep_version": __version__,
           "params": stage.params(spec), "params_hash": _params_hash(stage.params(spec)), "inputs": inputs}
    try:
        if missing:
            raise KneeprepError(f"missing input(s): {', '.join(missing)} (run the earlier stages first)")
        if stage.name in PER_CASE_STAGES or stage.name == "report":
            # per-case / report stages write their files atomically in place
            summary = stage.run(spec, layout, layout.root)
        else:
            final = layout.stage_dir(stage.name)
            staging = Path(tempfile.mkdtemp(prefix=f".{stage.name}-", dir=layout.root))
            try:
                summary = stage.run(spec, layout, staging)
                old = None
                if final.exists():
                    old = final.with_name(f".{stage.name}-old-{int(time.time() * 1e6)}")
                    final.rename(old)
                staging.rename(final)
                if old is not None:
                    shutil.rmtree(old, ignore_errors=True)
            finally:
                if staging.exists():
                    shutil.rmtree(staging, ignore_errors=True)
        rec.update(status="ok", summary=summary or {},
                   outputs=[str(p) for p in stage.outputs(spec, layout)])
        return rec
    except Exception as e:  # noqa: BLE001 - recorded then re-raised with the stage name
        rec.update(error=f"{type(e).__name__}: {e}", traceback=traceback.format_exc(limit=8))
        raise StageError(stage.name, e) from e
    finally:
        rec["seconds"] = round(time.perf_counter() - t0, 3)
        _record(layout, stage.name, rec, spec)


def _record(layout: Layout, name: str, rec: dict, spec: Specimen) -> None:
    manifest = read_manifest(layout)
    manifest.setdefault("specimen", {"id": spec.id, "side": spec.side, "file": str(spec.path),
                                     "file_hash": file_hash(spec.path)})
    manifest["specimen"]["file_hash"] = file_hash(spec.path)
    manifest["kneeprep_version"] = __version__
    manifest.setdefault("stages", {})[name] = rec
    write_json_atomic(layout.manifest, manifest)


def build(spec: Specimen, out: str | Path, until: str | None = None, force: bool = False,
          only: list[str] | None = None, progress: bool = True,
          stage_defs: dict[str, Stage] | None = None) -> dict:
    """Run the stages in order, skipping those that are up to date.

    Returns {stage: "ran" | "skipped" | "not applicable"}.
    Raises StageError naming the failed stage; earlier results stay intact.
    """
    if stage_defs is None:
        from .stage_defs import STAGE_DEFS as stage_defs

    layout = Layout.of(out)
    if until is not None and until not in STAGES:
        raise KneeprepError(f"--until: unknown stage {until!r}; stages are {', '.join(STAGES)}")
    names = list(STAGES[: STAGES.index(until) + 1]) if until else list(STAGES)
    if only:
        names = [n for n in names if n in only]
    status: dict[str, str] = {}
    todo = [stage_defs[n] for n in names if n in stage_defs]
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    console = Console(stderr=True)
    token = SHOW_PROGRESS.set(bool(progress))
    try:
        with Progress(TextColumn("[bold]{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                      TimeElapsedColumn(), console=console, disable=not progress, transient=False) as bar:
            task = bar.add_task(f"building {spec.id}", total=len(todo))
            for st in todo:
                bar.update(task, description=f"{spec.id}: {st.name}")
                if not st.applies(spec):
                    status[st.name] = "not applicable"
                elif not force and is_up_to_date(st, spec, layout, read_manifest(layout)):
                    status[st.name] = "skipped"
                else:
                    run_stage(st, spec, layout)
                    status[st.name] = "ran"
                bar.advance(task)
            bar.update(task, description=f"{spec.id}: done")
    finally:
        SHOW_PROGRESS.reset(token)
    return status

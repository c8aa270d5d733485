"""The concrete stages: which files each reads, which parameters it hashes,
and which library function does the work.  Library modules are imported inside
the run functions so `kneeprep --help` stays fast."""
from __future__ import annotations

from pathlib import Path

from .errors import KneeprepError
from .layout import Layout
from .specimen import Specimen
from .stages import Stage
from .structures import CARTILAGES, MENISCI


def _soft(spec: Specimen) -> list[str]:
    return [s for s in spec.data.structures if s in CARTILAGES + MENISCI]


def _cases(spec: Specimen) -> list[str]:
    return [c.name for c in spec.data.cases]


def _conditions(spec: Specimen) -> list[str]:
    from .model.conditions import expand_conditions
    return [c.name for c in expand_conditions(list(spec.data.conditions))]


# -- images -------------------------------------------------------------------
def _images_run(spec: Specimen, layout: Layout, out: Path) -> dict:
    from .imaging.params import ImagingParams
    from .imaging.stage import run_images
    im = spec.data.images
    params = ImagingParams(ct_series_uid=im.ct.series_uid if im.ct else None,
                           mr_series_uid=im.mr.series_uid if im.mr else None,
                           registration=spec.data.registration, mr_interpolation=spec.data.mr_interpolation)
    return run_images(im.ct.path if im.ct else None, im.mr.path if im.mr else None, params, out)


def _images_inputs(spec: Specimen, layout: Layout) -> list[Path]:
    im = spec.data.images
    return [r.path for r in (im.ct, im.mr) if r is not None]


# -- segment ------------------------------------------------------------------
def _segment_inputs(spec: Specimen, layout: Layout) -> list[Path]:
    paths = [lm.path for lm in spec.data.labels]
    if spec.starts_from == "images":
        paths += [p for p in (layout.ct, layout.mr)]
    if spec.data.landmarks:
        paths.append(spec.data.landmarks.path)
    return paths


def _segment_run(spec: Specimen, layout: Layout, out: Path) -> dict:
    from .imaging.stage import run_segment
    user = [{"path": lm.path, "mapping": dict(lm.mapping), "frame": lm.grid} for lm in spec.data.labels]
    seeds = spec.data.landmarks.path if spec.data.landmarks else None
    images_dir = layout.images if spec.starts_from == "images" else None
    return run_segment(images_dir, spec.data.segmentation, user, seeds, out)


# -- surfaces -----------------------------------------------------------------
def _surfaces_inputs(spec: Specimen, layout: Layout) -> list[Path]:
    if spec.starts_from == "surfaces":
        return [spec.data.surfaces.files[s] for s in spec.data.structures]
    return [layout.labels]


def _surfaces_run(spec: Specimen, layout: Layout, out: Path) -> dict:
    from .geometry.surfaces import read_surface, surface_report, write_surface
    from .io_util import write_json_atomic
    from .model.model import TriSurface
    from .structures import DEFAULT_LABELS
    if spec.starts_from == "surfaces":
        report = {}
        for s in spec.data.structures:
            src = spec.data.surfaces.files[s]
            surf = read_surface(src)
            surf = TriSurface(surf.vertices * spec.data.surfaces.scale, surf.faces)
            write_surface(surf, out / f"{s}.stl")
            rep = surface_report(surf)
            rep["source"] = str(src)
            report[s] = rep
        write_json_atomic(out / "surface_report.json", report)
        return {"structures": list(report), "source": "surfaces.files"}
    from .geometry.surfaces import run_surfaces
    mapping = {s: DEFAULT_LABELS[s] for s in spec.data.structures}
    return run_surfaces(layout.labels, mapping, spec.data.surfaces.params, out)


def _surfaces_outputs(spec: Specimen, layout: Layout) -> list[Path]:
    return [layout.surface(s) for s in spec.data.structures] + [layout.surfaces / "surface_report.json"]


# -- mesh ---------------------------------------------------------------------
def mesh_params(spec: Specimen):
    """The mesh stage's parameters: the specimen's `mesh` section with the side of the
    specimen and the `quality` thresholds the section does not set itself."""
    m, q = spec.data.mesh, spec.data.quality
    upd = {"side": spec.side}
    for f in ("min_scaled_jacobian", "max_aspect_ratio"):
        if f not in m.model_fields_set:
            upd[f] = getattr(q, f)
    return m.model_copy(update=upd)


def _mesh_run(spec: Specimen, layout: Layout, out: Path) -> dict:
    from .geometry.mesh_stage import run_mesh
    return run_mesh(layout.surfaces, _soft(spec), mesh_params(spec), out)


# -- assemble -----------------------------------------------------------------
def _assemble_inputs(spec: Specimen, layout: Layout) -> list[Path]:
    p = [layout.surface(s) for s in spec.data.structures]
    if spec.data.menisci.enabled:
        p += [layout.hex_mesh(s) for s in spec.data.structures if s in MENISCI]
    if spec.data.landmarks:
        p.append(spec.data.landmarks.path)
    return p + list(spec.data.overlays)


def _assemble_run(spec: Specimen, layout: Layout, out: Path) -> dict:
    from .model.assemble import run_assemble
    summary = run_assemble(spec, layout, out) or {}
    if spec.data.overlays:
        from .formats.native import read_kdeck, write_kdeck
        from .loop.effects import apply_effects
        from .loop.run import load_overlay_effects
        model_path = out / layout.model.name
        model = read_kdeck(model_path)
        applied = []
        for ov in spec.data.overlays:
            effects = load_overlay_effects(ov)
            model = apply_effects(model, effects)
            applied += [{"overlay": str(ov), "effect": e.key, "values": v.tolist()} for e, v in effects]
        model.meta["overlays"] = ";".join(str(o) for o in spec.data.overlays)
        write_kdeck(model, model_path)
        summary["overlays_applied"] = applied
    return summary


# -- decks / solve / post / report ---------------------------------------------
def _decks_run(spec: Specimen, layout: Layout, out: Path) -> dict:
    from .model.assemble import run_decks
    return run_decks(spec, layout)


def _decks_outputs(spec: Specimen, layout: Layout) -> list[Path]:
    return [layout.kdeck(c, k) for c in _conditions(spec) for k in _cases(spec)] + \
           [layout.inp(c, k) for c in _conditions(spec) for k in _cases(spec)]


def solve_cases(spec: Specimen, layout: Layout, pairs: list[tuple[str, str]]) -> dict:
    from .solver.run import solve_deck
    from .stages import SHOW_PROGRESS
    done = {}
    for c, k in pairs:
        res = solve_deck(layout.kdeck(c, k), layout.case_dir(c, k), progress=SHOW_PROGRESS.get(),
                         params=spec.data.solver)
        done[f"{c}/{k}"] = {"complete": bool(res.complete), "frames": int(len(res.time)), "message": res.message}
    return done


def _solve_run(spec: Specimen, layout: Layout, out: Path) -> dict:
    return solve_cases(spec, layout, case_pairs(spec))


def case_pairs(spec: Specimen, condition: str | None = None, case: str | None = None) -> list[tuple[str, str]]:
    """(condition, case) pairs declared by a specimen, optionally filtered to one."""
    pairs = [(c, k) for c in _conditions(spec) for k in _cases(spec)]
    if condition is not None and condition not in {c for c, _ in pairs}:
        raise KneeprepError(f"--condition {condition!r}: not declared in {spec.path}")
    if case is not None and case not in {k for _, k in pairs}:
        raise KneeprepError(f"--case {case!r}: not declared in {spec.path}")
    return [(c, k) for c, k in pairs if (condition in (None, c)) and (case in (None, k))]


def post_cases(spec: Specimen, layout: Layout, pairs: list[tuple[str, str]]) -> dict:
    from .post.stage import run_post
    return {f"{c}/{k}": run_post(layout.kdeck(c, k), layout.results(c, k), layout.case_dir(c, k), spec.side)
            for c, k in pairs}


def _post_run(spec: Specimen, layout: Layout, out: Path) -> dict:
    return post_cases(spec, layout, case_pairs(spec))


def _report_run(spec: Specimen, layout: Layout, out: Path) -> dict:
    from .post.stage import run_report
    return run_report(layout.root, layout.report)


def _report_inputs(spec: Specimen, layout: Layout) -> list[Path]:
    """What the report shows: per-case tables and the earlier stages' JSON summaries (not the
    manifest itself, which every stage rewrites)."""
    p = [layout.surfaces / "surface_report.json", layout.mesh / "mesh_quality.json",
         layout.assemble / "assemble_report.json"]
    if spec.data.cases:
        p += [f for c, k in case_pairs(spec) for f in (layout.kinematics(c, k), layout.forces(c, k))]
    return [x for x in p if x.exists()]


def _always(spec: Specimen) -> bool:
    return True


def _has_cases(spec: Specimen) -> bool:
    return bool(spec.data.cases)


STAGE_DEFS: dict[str, Stage] = {
    "images": Stage(
        "images", lambda s: s.starts_from == "images", _images_inputs,
        lambda s: {"registration": s.data.registration.model_dump(), "interp": s.data.mr_interpolation,
                   "series": s.data.images.model_dump(mode="json")}, _images_run,
        lambda s, L: [L.ct, L.registration] if s.data.images.mr else [L.ct],
        "read CT and MR, register MR to CT, resample MR into the CT grid"),
    "segment": Stage(
        "segment", lambda s: s.starts_from in ("images", "labels"), _segment_inputs,
        lambda s: {"segmentation": s.data.segmentation.model_dump(), "labels": [lm.model_dump(mode="json") for lm in s.data.labels],
                   "structures": s.data.structures},
        _segment_run, lambda s, L: [L.labels], "CT -> bone labels, MR -> cartilage and menisci"),
    "surfaces": Stage(
        "surfaces", _always, _surfaces_inputs,
        lambda s: {"params": s.data.surfaces.params.model_dump(), "scale": s.data.surfaces.scale, "structures": s.data.structures},
        _surfaces_run, _surfaces_outputs, "labels -> smoothed, decimated, watertight surfaces"),
    "mesh": Stage(
        "mesh", lambda s: bool(_soft(s)), lambda s, L: [L.surface(x) for x in s.data.structures],
        lambda s: {"mesh": mesh_params(s).model_dump(mode="json")}, _mesh_run,
        lambda s, L: [L.hex_mesh(x) for x in _soft(s)] + [L.mesh / "mesh_quality.json"],
        "morph hex templates onto cartilage and menisci"),
    "assemble": Stage(
        "assemble", _always, _assemble_inputs,
        lambda s: {k: getattr(s.data, k).model_dump(mode="json") for k in ("ligaments", "menisci", "contact", "materials")}
        | {"side": s.side, "overlays": [str(o) for o in s.data.overlays]},
        _assemble_run, lambda s, L: [L.model], "bodies, ligaments, menisci, contact, materials -> model"),
    "decks": Stage(
        "decks", _has_cases, lambda s, L: [L.model],
        lambda s: {"cases": [c.model_dump(mode="json") for c in s.data.cases],
                   "conditions": [c.model_dump(mode="json") for c in s.data.conditions]}, _decks_run, _decks_outputs,
        "conditions x load cases -> .inp and .kdeck"),
    "solve": Stage(
        "solve", _has_cases, lambda s, L: [L.kdeck(c, k) for c in _conditions(s) for k in _cases(s)],
        lambda s: {"solver": s.data.solver.model_dump()}, _solve_run,
        lambda s, L: [L.results(c, k) for c in _conditions(s) for k in _cases(s)], "run the bundled explicit solver"),
    "post": Stage(
        "post", _has_cases,
        lambda s, L: [p for c in _conditions(s) for k in _cases(s) for p in (L.kdeck(c, k), L.results(c, k))],
        lambda s: {"side": s.side}, _post_run,
        lambda s, L: [L.kinematics(c, k) for c in _conditions(s) for k in _cases(s)],
        "Grood-Suntay kinematics, forces, contact"),
    "report": Stage(
        "report", _always, lambda s, L: _report_inputs(s, L),
        lambda s: {}, _report_run, lambda s, L: [L.report / "index.html"], "HTML report with figures and tables"),
}

"""`kneeprep loop`: compare a specimen's model with measured trials, trace the
residual to a missing effect, add it as an overlay, report before and after.

Writes into OUT/loop/:
  loop_report.json   keys: trials, candidates, effects_added, overlay, rounds, timing
  report.html        tables and plots of model vs measured before/after
  overlay.yaml       the effects added, with parameters, evidence and provenance
  specimen.overlay.yaml  a copy of the user's specimen that applies overlay.yaml
                         (the user's file is never touched)
"""
from __future__ import annotations

import json
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import yaml

from .. import __version__
from ..errors import KneeprepError
from ..io_util import _json_default, file_hash, write_json_atomic, write_text_atomic
from ..model.model import Model
from .checks import check_frames, check_side, check_units
from .diagnose import LoopSettings, Trial, diagnose
from .effects import REGISTRY, apply_effects, apply_output_effects, candidates as all_candidates


@dataclass
class CaseSimulator:
    """Picklable simulate(effects) for the loop: one solver run per load case.

    models: case name -> Model (the deck of that case and condition).
    trial_cases: trial name -> case name.
    """
    models: dict[str, Model]
    trial_cases: dict[str, str]
    side: str
    solver_options: dict | None = None
    cycles: dict[str, tuple[float, float]] | None = None  # trial -> (start_s, period_s)

    def __call__(self, effects) -> dict[str, dict]:
        return self.trial_tables(self.case_tables(effects))

    def case_tables(self, effects) -> dict[str, dict]:
        """One solver run per case with ``effects`` applied: case name -> kinematics table."""
        from ..post.tables import kinematics_table
        from ..solver.run import run_model
        tables = {}
        for case, model in self.models.items():
            m = apply_effects(model, effects)
            res = run_model(m, progress=False, **(self.solver_options or {}))
            if not res.complete:
                raise KneeprepError(f"loop: simulation of case {case!r} did not complete: {res.message}")
            tables[case] = apply_output_effects(kinematics_table(m, res, self.side), effects)
        return tables

    def trial_tables(self, tables: dict[str, dict]) -> dict[str, dict]:
        """Per-trial tables from the case tables (cycle trials cut to their cycle, with cycle_pct)."""
        out = {}
        for t, c in self.trial_cases.items():
            tab = tables[c]
            if self.cycles and t in self.cycles:
                start, period = self.cycles[t]
                tt = tab["time_s"]
                w = (tt >= start - 1e-9) & (tt <= start + period + 1e-9)
                tab = {k: np.asarray(v)[w] for k, v in tab.items() if np.ndim(v) == 1 and len(v) == len(tt)}
                tab["cycle_pct"] = (tab["time_s"] - start) / period * 100.0
            out[t] = tab
        return out


def read_trial(path: str | Path, side: str = "right") -> dict:
    """Read a measured trial: kinematics CSV (results contract) or OpenSim .sto body
    transforms (metres -> mm, Grood-Suntay with the body frames as anatomical frames)."""
    from ..post import tables
    p = Path(path)
    if not p.exists():
        raise KneeprepError(f"measured trial not found: {p}")
    if p.suffix.lower() == ".sto":
        return tables.sto_kinematics(p, side=side)
    return tables.read_csv(p, allow_nan=True)


def _entry(e) -> dict:
    if isinstance(e, dict):
        return {"align": "time", "cycle_start_s": None, "cycle_period_s": None, **e}
    path, role, case = e
    return {"path": path, "role": role, "case": case, "align": "time", "cycle_start_s": None, "cycle_period_s": None}


def prepare_trials(entries: list, sim_tables: dict[str, dict], side: str = "right") -> tuple[list[Trial], dict]:
    """entries: dicts {path, role, case, align, cycle_start_s, cycle_period_s} (or (path, role,
    case) tuples). Checks NaN frames, units and side against the un-modified model's simulation
    of that case, and aligns cycle trials. Returns the trials and the alignment records."""
    from .align import cycle_align
    from .residuals import align
    trials, records = [], {}
    for e in map(_entry, entries):
        name = Path(e["path"]).name
        tab = check_frames(read_trial(e["path"], side), name)
        tab.pop("_dropped_frames", None)
        sim = sim_tables[e["case"]]
        by = "time_s"
        if e["align"] == "cycle":
            if e["cycle_start_s"] is None or e["cycle_period_s"] is None:
                raise KneeprepError(f"{name}: align=cycle needs cycle_start_s and cycle_period_s")
            tab, sim, rec = cycle_align(tab, sim, e["cycle_start_s"], e["cycle_period_s"], name=name)
            by = "cycle_pct"
            records[name] = rec
        check_units(tab, sim, name)
        _, s_on, m_on = align(sim, tab, by=by, trial=name)
        check_side(m_on, s_on, name)
        trials.append(Trial(name=name, table=tab, role=e["role"], align_by=by))
    return trials, records


def write_overlay(out_dir: Path, spec_path: Path, report: dict) -> tuple[Path, Path]:
    """Write overlay.yaml and a specimen copy that applies it; never touches the user's file."""
    stamp = datetime.now(timezone.utc).isoformat(timespec="seconds")
    overlay = {
        "kneeprep_overlay": 1,
        "created": stamp,
        "kneeprep_version": __version__,
        "specimen": str(spec_path),
        "specimen_hash": file_hash(spec_path),
        "effects": [{"name": e["name"], "target": e["target"], "kind": e["kind"], "params": e["params"],
                     "units": e["units"]} for e in report["effects_added"]],
        "evidence": [{"round": i + 1, "normalised_rms": r["normalised_rms"],
                      "ranking": [(c["effect"], c["target"], round(c["explained_fraction"], 4)) for c in r["candidates"][:5]]}
                     for i, r in enumerate(report["rounds"])],
    }
    ov = out_dir / "overlay.yaml"
    overlay = json.loads(json.dumps(overlay, default=_json_default))  # plain floats for YAML
    write_text_atomic(ov, yaml.safe_dump(overlay, sort_keys=False))
    # the user's specimen as validated, every path already absolute (so the copy works from
    # OUT/loop/), plus the overlay
    from ..specimen import load_specimen
    user = load_specimen(spec_path).data.model_dump(mode="json")
    user["overlays"] = list(user["overlays"]) + [str(ov)]
    sp = out_dir / "specimen.overlay.yaml"
    write_text_atomic(sp, "# Written by kneeprep loop: the user's specimen plus the overlay of effects found.\n"
                      + yaml.safe_dump(user, sort_keys=False))
    return ov, sp


def load_overlay_effects(path: str | Path) -> list:
    """(Effect, values) pairs of an overlay file, for the assemble stage."""
    ov = yaml.safe_load(Path(path).read_text())
    out = []
    for e in ov.get("effects", []):
        if e["name"] not in REGISTRY:
            raise KneeprepError(f"{path}: unknown effect {e['name']!r}")
        eff = REGISTRY[e["name"]]
        if e.get("target"):
            eff = eff.with_target(e["target"])
        out.append((eff, np.array([e["params"][p.name] for p in eff.params], float)))
    return out


def run_loop(models: dict[str, Model], entries: list, side: str, out_dir: str | Path,
             spec_path: str | Path | None = None, candidate_names: list[str] | None = None,
             settings: LoopSettings | None = None, workers: int = 2,
             solver_options: dict | None = None, progress=print, candidate_effects: list | None = None) -> dict:
    """Run the whole loop for measured trials ``entries`` (dicts or (path, role, case))."""
    t0 = time.perf_counter()
    out_dir = Path(out_dir)
    ents = [_entry(e) for e in entries]
    cycles = {Path(e["path"]).name: (e["cycle_start_s"], e["cycle_period_s"]) for e in ents if e["align"] == "cycle"}
    sim = CaseSimulator(models, {Path(e["path"]).name: e["case"] for e in ents}, side, solver_options, cycles)
    base_tables = sim.case_tables([])   # the un-modified model: checks, alignment and the diagnosis base
    trials, alignment = prepare_trials(ents, base_tables, side)
    first = next(iter(models.values()))
    cands = candidate_effects or all_candidates(first, candidate_names)
    base_sim = sim.trial_tables(base_tables)
    if workers > 1:
        with ProcessPoolExecutor(workers) as pool:
            rep = diagnose(sim, trials, cands, settings, map_fn=pool.map, progress=progress, base_sim=base_sim)
    else:
        rep = diagnose(sim, trials, cands, settings, progress=progress, base_sim=base_sim)
    rep.pop("_added", None)
    curves = {"base": rep.pop("_base_sim"), "final": rep.pop("_final_sim"), "trials": trials}
    report = {
        "trials": {name: {"role": rep["before"][name]["role"],
                          "dofs": {d: {"before": rep["before"][name]["dofs"][d], "after": rep["after"][name]["dofs"][d]}
                                   for d in rep["before"][name]["dofs"]}}
                   for name in rep["before"]},
        "candidates": rep["rounds"][0]["candidates"] if rep["rounds"] else [],
        "effects_added": rep["effects_added"],
        "rounds": rep["rounds"],
        "n_simulations": rep["n_simulations"],
        "alignment": alignment,
        "settings": rep["settings"],
    }
    write_json_atomic(out_dir / "loop_report.json", report)  # kept even if the overlay step fails
    if spec_path is not None:
        ov, sp = write_overlay(out_dir, Path(spec_path), report)
        report["overlay"] = str(ov)
        report["overlay_specimen"] = str(sp)
    else:
        report["overlay"] = None
    report["seconds"] = round(time.perf_counter() - t0, 2)
    write_json_atomic(out_dir / "loop_report.json", report)
    from .report import write_loop_html
    write_loop_html(out_dir, report, curves)
    return report


def run_loop_cli(args) -> int:
    """Entry of `kneeprep loop SPEC --measured F [...] --case C [--condition N] [--holdout F ...] --out DIR`."""
    from ..formats.native import read_kdeck
    from ..layout import Layout, build_dir
    from ..specimen import load_specimen
    from ..stages import build
    spec = load_specimen(args.spec)
    out = build_dir(args.out, spec.id)
    entries = [(str(Path(p).resolve()), "fit", args.case) for p in args.measured]
    entries += [(str(Path(p).resolve()), "holdout", args.case) for p in args.holdout]
    if not entries:
        entries = [m.model_dump(mode="json", exclude={"condition"}) for m in spec.data.measured]
        conds = {m.condition for m in spec.data.measured}
        if len(conds) > 1:
            raise KneeprepError(f"{spec.path}: measured trials span conditions {sorted(conds)}; run the loop per condition with --condition")
        condition = conds.pop() if conds else args.condition
    else:
        condition = args.condition
        if args.case is None:
            raise KneeprepError("--case is required with --measured")
    if not entries:
        raise KneeprepError(f"no measured trials: give --measured FILE or list them under `measured:` in {spec.path}")
    build(spec, out, until="decks")
    L = Layout.of(out)
    models = {c: read_kdeck(L.kdeck(condition, c)) for c in sorted({_entry(e)["case"] for e in entries})}
    meshes = {m: str(L.hex_mesh(m)) for m in ("medial_meniscus", "lateral_meniscus")}
    if all(Path(p).exists() for p in meshes.values()):
        for m in models.values():   # for the `menisci` candidate effect
            m.meta.setdefault("meniscus_meshes", meshes)
    cands = all_candidates(next(iter(models.values())), getattr(args, "effects", None), getattr(args, "structures", None))
    settings = LoopSettings(max_nfev=getattr(args, "max_nfev", 40))
    rep = run_loop(models, entries, spec.side, L.loop, spec_path=spec.path, candidate_effects=cands,
                   settings=settings, workers=getattr(args, "workers", 2))
    print(f"effects added: {[e['name'] + (':' + e['target'] if e['target'] else '') for e in rep['effects_added']] or 'none needed'}")
    print(f"report: {L.loop / 'report.html'}")
    return 0

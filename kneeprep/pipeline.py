"""Support for the Snakemake pipeline (pipelines/workflow/Snakefile).

The Snakefile holds no logic: it asks this module which specimens, conditions and
load cases a configuration names, and where their files go (kneeprep.layout).
"""
from __future__ import annotations

from pathlib import Path

from .errors import KneeprepError


def specimens(config: dict) -> dict[str, str]:
    """Specimen name -> absolute specimen.yaml path, checked to exist."""
    out = {}
    for name, path in (config.get("specimens") or {}).items():
        p = Path(path).resolve()
        if not p.exists():
            raise KneeprepError(f"pipeline config: specimens.{name}: file not found: {p}")
        out[name] = str(p)
    if not out:
        raise KneeprepError("pipeline config: `specimens` is empty")
    return out


def cases(config: dict, specimen: str) -> list[tuple[str, str]]:
    """(condition, case) pairs to run for one specimen, after the config's filters."""
    from .specimen import load_specimen
    from .stage_defs import case_pairs
    spec = load_specimen(specimens(config)[specimen])
    pairs = case_pairs(spec)
    want_c = (config.get("conditions") or {}).get(specimen)
    want_k = (config.get("cases") or {}).get(specimen)
    known_c = {c for c, _ in pairs}
    known_k = {k for _, k in pairs}
    for w, known, what in ((want_c, known_c, "conditions"), (want_k, known_k, "cases")):
        bad = sorted(set(w or []) - known)
        if bad:
            raise KneeprepError(f"pipeline config: {what}.{specimen}: {bad} not declared in {spec.path} "
                                f"(declared: {sorted(known)})")
    return [(c, k) for c, k in pairs if (not want_c or c in want_c) and (not want_k or k in want_k)]


def case_outputs(config: dict, specimen: str, out: str, filename: str) -> list[str]:
    """Per-case files in the same (relative or absolute) form as the rules' outputs,
    OUT/<specimen>/<condition>/<case>/<filename>, so Snakemake can match them."""
    return [f"{out}/{specimen}/{c}/{k}/{filename}" for c, k in cases(config, specimen)]


def executable() -> str:
    """The kneeprep command of the Python running Snakemake (so rules work without an
    activated virtual environment); falls back to `kneeprep` on the PATH."""
    import shutil
    import sys
    cand = Path(sys.executable).parent / "kneeprep"
    return str(cand) if cand.exists() else (shutil.which("kneeprep") or "kneeprep")

"""Shared machinery of the experiments: where the base model comes from, one condition x load
case run (model -> solver -> kinematics/forces tables on disk), and a parallel map over runs.

A run writes ``OUT/<condition>/<case>/kinematics.csv`` and ``forces.csv`` (the results contract of
DESIGN.md, written by :mod:`kneeprep.post.tables`) and ``run.json`` (solver status, wall time), so
an experiment's folder has the same per-condition layout as a build.
"""
from __future__ import annotations

import copy
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from ..errors import KneeprepError
from ..io_util import write_json_atomic
from ..model.model import Model
from ..model.params import ConditionParams

#: shortened laxity/passive timings (s) for quick looks and tests; the defaults of the load-case
#: classes are the "full" timing
FAST_TIMING = {"settle": 0.1, "flex_time": 0.3, "hold_time": 0.1, "ramp_time": 0.25}


def drop_patella(model: Model) -> Model:
    """A copy of a base model without the patella body, its springs and its contact pairs (a
    tibiofemoral-only model, for laxity tests that load no quadriceps)."""
    m = copy.deepcopy(model)
    if not any(b.name == "patella" for b in m.bodies):
        return m
    m.bodies = [b for b in m.bodies if b.name != "patella"]
    m.springs = [s for s in m.springs if "patella" not in (s.a.body, s.b.body)]
    m.contacts = [c for c in m.contacts if "patella" not in (c.master[0], c.slave[0])]
    return m


def load_base_model(source, *, patella: bool = True, menisci: bool = False, build_dir=None) -> Model:
    """The base model (no load case) an experiment starts from.

    Parameters
    ----------
    source : a :class:`~kneeprep.model.model.Model`; ``"lenhart2015"`` (the shipped knee,
        :func:`kneeprep.model.assemble.build_lenhart2015_model`); a base ``.kdeck`` file (e.g.
        ``OUT/assemble/model.kdeck``); a build directory holding ``assemble/model.kdeck``; or a
        specimen ``.yaml`` (built up to the assemble stage into ``build_dir``, default
        ``results/<specimen id>``, cached like ``kneeprep build``).
    patella : keep the patella (needed for cases with a quadriceps actuator); False drops it.
    menisci : lenhart2015 only: build the menisci (needs hex meshes; default off).

    Returns
    -------
    Model with ``meta['side']`` set.
    """
    if isinstance(source, Model):
        m = copy.deepcopy(source)
    elif str(source) == "lenhart2015":
        from ..model.assemble import build_lenhart2015_model
        m = build_lenhart2015_model(menisci=menisci, patella=patella)
        m.meta.setdefault("side", "right")
    else:
        p = Path(source)
        if p.is_dir():
            p = p / "assemble" / "model.kdeck"
        if p.suffix in (".yaml", ".yml"):
            from ..layout import Layout, build_dir as default_build_dir
            from ..specimen import load_specimen
            from ..stages import build
            spec = load_specimen(p)
            out = default_build_dir(build_dir, spec.id)
            build(spec, out, until="assemble", progress=False)
            p = Layout.of(out).model
            from ..formats.native import read_kdeck
            m = read_kdeck(p)
            m.meta.setdefault("side", spec.side)
        elif p.suffix == ".kdeck":
            if not p.is_file():
                raise KneeprepError(f"{p}: base model deck not found")
            from ..formats.native import read_kdeck
            m = read_kdeck(p)
        else:
            raise KneeprepError(f"experiment source {source!r}: expected 'lenhart2015', a .kdeck, a build "
                                f"directory or a specimen .yaml")
    if m.steps or m.loads:
        raise KneeprepError(f"experiment source {source!r}: the model already has a load case (need a base model)")
    if not patella:
        m = drop_patella(m)
    m.meta.setdefault("side", "right")
    return m


def run_one(base: Model, condition: ConditionParams, case, out_dir, solver_options: dict | None = None) -> dict:
    """Apply ``condition`` and ``case`` to ``base``, solve, write the tables.

    Parameters
    ----------
    base : base Model (no load case)
    condition : an expanded ConditionParams (no sweep_values)
    case : a LoadCaseParams variant (LaxityCase, GaitCase, ...), or an experiment case with
        ``name``, ``kind`` and ``build(model, side) -> Model`` (e.g. sweeps.SwingPhaseCase)
    out_dir : experiment folder; files go to ``out_dir/<condition>/<case>/``
    solver_options : SolverParams overrides passed to :func:`kneeprep.solver.run.run_model`

    Returns
    -------
    dict: condition, case, dir, complete, message, wall_s, frames, kinematics (path), forces (path).
    A run that stops early still writes its tables (``complete`` False).  A case whose building
    fails with a SolverError (a calibration run that stopped) is recorded the same way with no
    tables (``kinematics`` / ``forces`` None, ``frames`` 0), so one condition does not stop a sweep.
    """
    from ..errors import SolverError
    from ..model.conditions import apply_condition
    from ..model.loads import make_case
    from ..post.tables import forces_table, kinematics_table, write_csv
    from ..solver.run import run_model

    side = base.meta.get("side", "right")
    d = Path(out_dir) / condition.name / case.name
    d.mkdir(parents=True, exist_ok=True)
    cm = apply_condition(base, condition)
    t0 = time.perf_counter()
    try:
        m = case.build(cm, side) if hasattr(case, "build") else make_case(cm, case, side)
    except SolverError as e:     # e.g. a calibration run of a CalibratedGaitCase stopped
        info = {"condition": condition.name, "case": case.name, "dir": str(d), "complete": False,
                "message": f"building the case failed: {e}", "wall_s": round(time.perf_counter() - t0, 2),
                "frames": 0, "kinematics": None, "forces": None}
        write_json_atomic(d / "run.json", info)
        return info
    t0 = time.perf_counter()
    try:
        res = run_model(m, progress=False, **(solver_options or {}))
    except SolverError as e:
        res = getattr(e, "results", None)
        if res is None or len(res.time) == 0:
            raise
    wall = time.perf_counter() - t0
    kin = kinematics_table(m, res, side)
    frc = forces_table(m, res, side)
    meta = {"kneeprep": "kinematics table", "side": side, "condition": condition.name, "case": case.name,
            "case_kind": case.kind, "complete": str(bool(res.complete))}
    kp = write_csv(d / "kinematics.csv", kin, meta)
    fp = write_csv(d / "forces.csv", frc, {**meta, "kneeprep": "forces table"})
    info = {"condition": condition.name, "case": case.name, "dir": str(d), "complete": bool(res.complete),
            "message": res.message, "wall_s": round(wall, 2), "frames": int(len(res.time)),
            "kinematics": str(kp), "forces": str(fp)}
    write_json_atomic(d / "run.json", info)
    return info


def _run_star(args):
    return run_one(*args)


def _done(out_dir, condition, case) -> dict | None:
    import json
    p = Path(out_dir) / condition.name / case.name / "run.json"
    if not p.is_file():
        return None
    info = json.loads(p.read_text())
    k = info.get("kinematics")
    return info if k and Path(k).is_file() else None


def run_many(base: Model, jobs_list: list[tuple], out_dir, solver_options: dict | None = None,
             jobs: int = 1, reuse: bool = False) -> list[dict]:
    """Run several (condition, case) pairs, in ``jobs`` worker processes (1 = in this process).

    ``reuse``: a pair whose ``run.json`` and kinematics table already exist in ``out_dir`` is not
    run again (its recorded result is returned).  Returns the :func:`run_one` dicts in the order
    of ``jobs_list``."""
    if reuse:
        have = [_done(out_dir, c, k) for c, k in jobs_list]
        todo = [p for p, h in zip(jobs_list, have) if h is None]
        new = iter(run_many(base, todo, out_dir, solver_options, jobs) if todo else [])
        return [h if h is not None else next(new) for h in have]
    work = [(base, c, k, out_dir, solver_options) for c, k in jobs_list]
    if jobs <= 1 or len(work) <= 1:
        return [run_one(*w) for w in work]
    with ProcessPoolExecutor(max_workers=min(jobs, len(work)), initializer=_one_thread) as ex:
        return list(ex.map(_run_star, work))


def _one_thread():
    """Worker initializer: one numba thread per worker process (the workers share the cores)."""
    try:
        import numba
        numba.set_num_threads(1)
    except Exception:  # noqa: BLE001 - no numba threading layer: nothing to limit
        pass


def write_summary(path, obj) -> Path:
    """Write a JSON summary atomically with NaN/inf as null (strict JSON) and numpy values as
    plain numbers."""
    import math

    def clean(o):
        if isinstance(o, dict):
            return {k: clean(v) for k, v in o.items()}
        if isinstance(o, (list, tuple)):
            return [clean(v) for v in o]
        if isinstance(o, np.ndarray):
            return clean(o.tolist())
        if isinstance(o, (float, np.floating)):
            return float(o) if math.isfinite(o) else None
        if isinstance(o, (np.integer, np.bool_)):
            return o.item()
        return o
    write_json_atomic(path, clean(obj))
    return Path(path)


def read_table(info: dict) -> dict[str, np.ndarray]:
    """The kinematics table of a :func:`run_one` result (KneeprepError for a run that has none)."""
    from ..post.tables import read_csv
    if not info.get("kinematics"):
        raise KneeprepError(f"{info.get('condition')}/{info.get('case')}: no kinematics table ({info.get('message')})")
    return read_csv(info["kinematics"], required=None, allow_nan=True)


def savefig(fig, path) -> Path:
    """Save a matplotlib figure atomically as PNG (150 dpi) and close it."""
    from ..io_util import atomic_path
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=150, bbox_inches="tight", format="png")
    import matplotlib.pyplot as plt
    plt.close(fig)
    return path


def pyplot():
    """matplotlib.pyplot with the non-interactive Agg backend."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def write_rows(path, header: list[str], rows: list[list]) -> Path:
    """Write a plain CSV (header + rows; floats in full precision, None -> empty) atomically."""
    import csv
    import io
    from ..io_util import atomic_path
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    for r in rows:
        w.writerow(["" if v is None else (repr(float(v)) if isinstance(v, (float, np.floating)) else v) for v in r])
    path = Path(path)
    with atomic_path(path) as tmp:
        tmp.write_text(buf.getvalue())
    return path

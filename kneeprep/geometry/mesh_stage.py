"""The ``mesh`` stage: hex templates morphed onto the specimen's cartilage and meniscus surfaces.

Inputs: ``surfaces_dir/<structure>.stl`` (binary or ASCII STL, mm, specimen frame) plus the bone
surfaces ``femur.stl``, ``tibia.stl``, ``patella.stl`` when present (they give the cartilage's
deep face).  Outputs in ``out_dir`` (written to a temporary folder, then moved in place):

* ``<structure>.vtu``: hex8 (VTK_HEXAHEDRON = Abaqus C3D8 node order), cell data: the quality
  metrics of kneeprep.geometry.quality.hex_quality, ``axis1``/``axis2``/``axis3`` (3 components
  each) and ``element_axes`` (9 components, rows axis1, axis2, axis3), ``fiber`` (= axis 3),
  ``eset_<name>`` int8 masks of the element sets, ``surf_<name>`` int8 bit masks of the element
  faces (bit f = face f, Abaqus S(f+1)); point data ``set_<name>`` int8 masks of the node sets.
* ``mesh_quality.json``: per structure the morph report (alignment, quality, distances, volumes,
  checks, warnings, timings).
"""
from __future__ import annotations

import shutil
import tempfile
import time
import warnings as _warnings
from pathlib import Path

import numpy as np

from kneeprep.errors import MeshError
from kneeprep.geometry.mesh_params import MeshParams
from kneeprep.io_util import write_json_atomic
from kneeprep.model.model import HexBody, TriSurface
from kneeprep.structures import CARTILAGES, MENISCI, UNDERLYING_BONE


def _read_stl(path: Path) -> TriSurface:
    import trimesh
    try:
        m = trimesh.load(path, file_type="stl", process=True, force="mesh")
    except Exception as e:  # noqa: BLE001 - re-raised with the file name
        raise MeshError(f"{path}: cannot read STL ({e})") from e
    if len(m.faces) == 0:
        raise MeshError(f"{path}: STL has no triangles")
    return TriSurface(np.asarray(m.vertices, float), np.asarray(m.faces, np.int64))


def write_hex_vtu(result, path: Path) -> None:
    """Write a MorphResult as the stage's VTU (see module docstring)."""
    from kneeprep.geometry.quality import hex_quality, write_quality_vtu
    from kneeprep.geometry.templates import sets_to_arrays
    q = hex_quality(result.nodes, result.elements)
    pd, cd = sets_to_arrays(len(result.nodes), result.elements, result.node_sets,
                            result.element_sets, result.surfaces)
    ax = result.element_axes
    cd.update({"axis1": ax[:, 0], "axis2": ax[:, 1], "axis3": ax[:, 2], "fiber": ax[:, 2],
               "element_axes": ax.reshape(len(ax), 9)})
    write_quality_vtu(result.nodes, result.elements, q, path, extra_cell_data=cd, point_data=pd)


#: Modules whose upper-case bool / int / float constants are algorithm switches of the morph
#: (measured variants, docs/meshing.md "Developer switches"); not MeshParams fields.
SWITCH_MODULES = ("kneeprep.geometry.morph", "kneeprep.geometry.plate_relax",
                  "kneeprep.geometry.meniscus_horn", "kneeprep.geometry.rimline",
                  "kneeprep.geometry.repair", "kneeprep.geometry.face_fit_max",
                  "kneeprep.geometry.closed_femoral", "kneeprep.geometry.closed_patellar",
                  "kneeprep.geometry.meniscus_tip", "kneeprep.geometry.meniscus_reg",
                  "kneeprep.geometry.laplace_columns", "kneeprep.geometry.opt_restarts",
                  "kneeprep.geometry.global_opt")


def developer_switches() -> dict[str, bool | int | float]:
    """The values of the morph's developer switches (module constants of SWITCH_MODULES that are
    bool, int or float; ``{"module.NAME": value}``), recorded in mesh_quality.json so a mesh
    says which algorithm variants made it, also when someone changed one in a session."""
    import importlib
    out = {}
    for mod in SWITCH_MODULES:
        m = importlib.import_module(mod)
        for k, v in sorted(vars(m).items()):
            if k.isupper() and not k.startswith("_") and isinstance(v, (bool, int, float)):
                out[f"{mod.rsplit('.', 1)[1]}.{k}"] = v
    return out


#: Relative morph times of the structures (sample build, session 8), to start the longest first
_COST = {"femoral_cartilage": 6.0, "patellar_cartilage": 1.5}


def mesh_workers(p: MeshParams, n_structures: int) -> int:
    """Worker processes for ``n_structures`` structures: ``p.workers`` when set, else the
    environment variable KNEEPREP_MESH_WORKERS (a positive int), else the CPUs this process may
    use; at most one per structure, and 1 where the platform cannot fork (the workers inherit
    the parent's module state, so a developer switch set in the caller holds in them)."""
    import multiprocessing as mp
    import os
    n = p.workers
    if n == 0:
        env = os.environ.get("KNEEPREP_MESH_WORKERS", "").strip()
        if env:
            try:
                n = int(env)
            except ValueError:
                n = 0
            if n < 1:
                raise MeshError(f"KNEEPREP_MESH_WORKERS={env!r}: expected a positive integer")
        else:
            n = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (
                os.cpu_count() or 1)
    if "fork" not in mp.get_all_start_methods():
        return 1
    return max(1, min(n, n_structures))


def _one_thread():
    """Worker initializer: one numba thread and one BLAS thread per worker (the workers share
    the cores).  Two workers whose BLAS (numpy's and scipy's OpenBLAS, 2 threads each on this
    box) each spread over both cores made the sample femoral mesh 30 s instead of 22 s in
    bench/bench_mesh.py (session 10: its L-BFGS-B optimisation calls BLAS in every step)."""
    try:
        import numba
        numba.set_num_threads(1)
    except Exception:  # noqa: BLE001 - no numba threading layer: nothing to limit
        pass
    from threadpoolctl import threadpool_limits
    threadpool_limits(limits=1)


def _mesh_one(s: str, surfaces_dir: Path, bones: dict, p: MeshParams, tmp: Path) -> dict:
    """Morph structure ``s``, write ``tmp/<s>.vtu`` and return its report (run in a worker or
    in the caller)."""
    from kneeprep.geometry.morph import morph_template
    from kneeprep.geometry.templates import load_open_template, load_template
    target = _read_stl(surfaces_dir / f"{s}.stl")
    bone = bones.get(UNDERLYING_BONE[s]) if s in CARTILAGES else None
    tpl = load_template(s, p.templates_dir)
    otpl = (load_open_template(s, p.templates_dir)
            if p.open_plate_template and s in CARTILAGES else None)
    res = morph_template(tpl, target, bone, p, name=s, open_template=otpl)
    write_hex_vtu(res, tmp / f"{s}.vtu")
    return res.report


def run_mesh(surfaces_dir, structures, params: MeshParams | None, out_dir) -> dict:
    """Mesh the given structures.

    Parameters
    ----------
    surfaces_dir : path
        Folder with ``<structure>.stl`` (mm, specimen frame) and optionally the bones.
    structures : list of str or None
        Structure names (kneeprep.structures); None = ``params.structures``.
    params : MeshParams or None
    out_dir : path
        Output folder (replaced atomically).

    Returns
    -------
    dict
        ``{"outputs": {structure: vtu path}, "quality": path of mesh_quality.json,
        "summary": {structure: {...}}, "warnings": [...]}``

    Raises
    ------
    MeshError
        Missing surface, unusable surface, template that does not fit.
    """
    p = params or MeshParams()
    surfaces_dir = Path(surfaces_dir); out_dir = Path(out_dir)
    structures = list(structures) if structures is not None else list(p.structures)
    for s in structures:
        if s not in CARTILAGES + MENISCI:
            raise MeshError(f"mesh: unknown structure {s!r}; expected one of "
                            f"{', '.join(CARTILAGES + MENISCI)}")
    missing = [s for s in structures if not (surfaces_dir / f"{s}.stl").exists()]
    if missing:
        raise MeshError(f"{surfaces_dir}: missing surface(s) " +
                        ", ".join(f"{m}.stl" for m in missing))
    bones = {}
    for b in ("femur", "tibia", "patella"):
        f = surfaces_dir / f"{b}.stl"
        if f.exists():
            bones[b] = _read_stl(f)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", dir=out_dir.parent))
    report, outputs, all_warn = {}, {}, []
    t0 = time.perf_counter()
    try:
        n_work = mesh_workers(p, len(structures))
        if n_work <= 1:
            reports = {s: _mesh_one(s, surfaces_dir, bones, p, tmp) for s in structures}
        else:  # longest first (the femoral sheet), so the workers finish together
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor
            order = sorted(structures, key=lambda s: -_COST.get(s, 1.0))
            with ProcessPoolExecutor(max_workers=n_work, mp_context=mp.get_context("fork"),
                                     initializer=_one_thread) as ex:
                futs = {s: ex.submit(_mesh_one, s, surfaces_dir, bones, p, tmp) for s in order}
                reports = {s: futs[s].result() for s in structures}
        for s in structures:  # in the caller's order, whatever order they were made in
            report[s] = reports[s]
            outputs[s] = str(out_dir / f"{s}.vtu")
            for w in report[s]["warnings"]:
                _warnings.warn(w, stacklevel=2)
                all_warn.append(w)
        summary = {s: dict(all_checks_pass=r["all_checks_pass"], **r["quality"],
                           distance_mm=r["distance_mm"], volume_error=r["volume_error"])
                   for s, r in report.items()}
        write_json_atomic(tmp / "mesh_quality.json", dict(
            units="mm", frame="specimen frame (surfaces' frame)", params=p.model_dump(),
            developer_switches=developer_switches(), summary=summary, structures=report,
            total_s=time.perf_counter() - t0))
        if out_dir.exists():
            old = out_dir.with_name(out_dir.name + ".old")
            if old.exists():
                shutil.rmtree(old)
            out_dir.rename(old)
            tmp.rename(out_dir)
            shutil.rmtree(old)
        else:
            tmp.rename(out_dir)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return dict(outputs=outputs, quality=str(out_dir / "mesh_quality.json"), summary=summary,
                warnings=all_warn)


def read_hex_body(vtu_path, name: str, material: str) -> HexBody:
    """Read a mesh-stage VTU into a :class:`kneeprep.model.model.HexBody`.

    Parameters
    ----------
    vtu_path : path of ``<structure>.vtu`` written by :func:`run_mesh`
    name : body name; material : material name

    Returns
    -------
    HexBody with nodes (n, 3) mm, elements (m, 8), element_axes (m, 3, 3) (rows = axes 1..3),
    node_sets / element_sets from the ``set_`` / ``eset_`` masks and surfaces from ``surf_``.
    """
    import meshio
    from kneeprep.geometry.templates import arrays_to_sets
    path = Path(vtu_path)
    if not path.exists():
        raise MeshError(f"{path}: no such mesh file")
    m = meshio.read(path)
    el = m.get_cells_type("hexahedron")
    if len(el) == 0:
        raise MeshError(f"{path}: no hexahedron cells")
    cd = {k: np.asarray(v[0]) for k, v in m.cell_data.items()}
    if "element_axes" in cd:
        axes = cd["element_axes"].reshape(-1, 3, 3).astype(float)
    elif all(f"axis{i}" in cd for i in (1, 2, 3)):
        axes = np.stack([cd[f"axis{i}"] for i in (1, 2, 3)], axis=1).astype(float)
    else:
        raise MeshError(f"{path}: cell data 'element_axes' (9 components) missing")
    ns, es, sf = arrays_to_sets(m.point_data, cd)
    return HexBody(name=name, nodes=np.asarray(m.points, float), elements=el.astype(np.int64),
                   material=material, element_axes=axes, node_sets=ns, element_sets=es,
                   surfaces=sf)

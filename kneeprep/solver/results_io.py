"""results.h5: HDF5 storage of kneeprep.model.results.Results (docs/results-format.md).

Layout (all datasets float64 unless noted, first axis = output frame)::

    /                      attrs: format="kneeprep-results", format_version=1,
                           units (JSON), complete (bool), message (str)
    /time (n,)  /step (n,) int64        attrs step_names (JSON list)
    /bodies/names (nb,) str  /bodies/poses (n, nb, 4, 4)
    /springs/names, /springs/structures (ns,) str, /springs/forces, /springs/lengths (n, ns)
    /contacts/names (nc,) str, /contacts/force (n, nc, 3), /contacts/area (n, nc),
                           /contacts/cop (n, nc, 3)
    /loads/names (nl,) str, /loads/values (n, nl), /loads/actuator_forces (n, nl)
    /hex/<name>/positions (n, nn, 3)
    /energy/<key> (n,)
    /meta                  attrs: one string per key

Written atomically (temporary file + rename).  Readable with h5py alone.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..errors import KneeprepError
from ..io_util import atomic_path
from ..model.model import UNITS
from ..model.results import Results

FORMAT = "kneeprep-results"
VERSION = 1


def _strs(g, name, items):
    g.create_dataset(name, data=np.array([str(s) for s in items], dtype=object),
                     dtype=__import__("h5py").string_dtype())


def write_results(results: Results, path: str | Path) -> None:
    """Write Results to ``path`` (HDF5, atomic).

    Parameters
    ----------
    results : Results
    path : destination file (parent folders are created).
    """
    import h5py
    r = results
    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w") as f:
            f.attrs["format"] = FORMAT
            f.attrs["format_version"] = VERSION
            f.attrs["units"] = json.dumps(UNITS)
            f.attrs["complete"] = bool(r.complete)
            f.attrs["message"] = str(r.message)
            f.create_dataset("time", data=np.asarray(r.time, float))
            d = f.create_dataset("step", data=np.asarray(r.step, np.int64))
            d.attrs["step_names"] = json.dumps(list(r.step_names))
            g = f.create_group("bodies")
            _strs(g, "names", r.body_names)
            g.create_dataset("poses", data=np.asarray(r.body_poses, float), compression="gzip", compression_opts=4)
            g = f.create_group("springs")
            _strs(g, "names", r.spring_names)
            _strs(g, "structures", r.spring_structures)
            n = len(r.time)
            ns = len(r.spring_names)
            g.create_dataset("forces", data=_arr(r.spring_forces, (n, ns)))
            g.create_dataset("lengths", data=_arr(r.spring_lengths, (n, ns)))
            g = f.create_group("contacts")
            nc = len(r.contact_names)
            _strs(g, "names", r.contact_names)
            g.create_dataset("force", data=_arr(r.contact_force, (n, nc, 3)))
            g.create_dataset("area", data=_arr(r.contact_area, (n, nc)))
            g.create_dataset("cop", data=_arr(r.contact_cop, (n, nc, 3)))
            g = f.create_group("loads")
            nl = len(r.load_names)
            _strs(g, "names", r.load_names)
            g.create_dataset("values", data=_arr(r.load_values, (n, nl)))
            g.create_dataset("actuator_forces", data=_arr(r.actuator_forces, (n, nl)))
            g = f.create_group("hex")
            for name, pos in r.hex_positions.items():
                g.create_group(name).create_dataset("positions", data=np.asarray(pos, float),
                                                    compression="gzip", compression_opts=4)
            g = f.create_group("energy")
            for k, v in r.energy.items():
                g.create_dataset(k, data=np.asarray(v, float))
            g = f.create_group("meta")
            for k, v in r.meta.items():
                g.attrs[str(k)] = str(v)


def _arr(a, shape):
    if a is None:
        return np.full(shape, np.nan)
    return np.asarray(a, float).reshape(shape)


def read_results(path: str | Path) -> Results:
    """Read ``results.h5`` written by :func:`write_results`.

    Raises
    ------
    KneeprepError if the file is missing, not a kneeprep results file, or of
    an unknown format version.
    """
    import h5py
    path = Path(path)
    if not path.is_file():
        raise KneeprepError(f"{path}: results file not found")
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise KneeprepError(f"{path}: not an HDF5 file ({e})") from None
    with f:
        if f.attrs.get("format") != FORMAT:
            raise KneeprepError(f"{path}: attribute 'format' is {f.attrs.get('format')!r}, expected {FORMAT!r}")
        ver = int(f.attrs.get("format_version", -1))
        if ver != VERSION:
            raise KneeprepError(f"{path}: format_version {ver} not supported (expected {VERSION})")

        def s(ds):
            return [x.decode() if isinstance(x, bytes) else str(x) for x in ds[()]]

        try:
            return Results(
                time=f["time"][()], step=f["step"][()], step_names=json.loads(f["step"].attrs["step_names"]),
                body_names=s(f["bodies/names"]), body_poses=f["bodies/poses"][()],
                spring_names=s(f["springs/names"]), spring_structures=s(f["springs/structures"]),
                spring_forces=f["springs/forces"][()], spring_lengths=f["springs/lengths"][()],
                contact_names=s(f["contacts/names"]), contact_force=f["contacts/force"][()],
                contact_area=f["contacts/area"][()], contact_cop=f["contacts/cop"][()],
                load_names=s(f["loads/names"]), load_values=f["loads/values"][()],
                actuator_forces=f["loads/actuator_forces"][()],
                hex_positions={k: f["hex"][k]["positions"][()] for k in f["hex"]},
                energy={k: f["energy"][k][()] for k in f["energy"]},
                complete=bool(f.attrs["complete"]), message=str(f.attrs["message"]),
                meta={k: str(v) for k, v in f["meta"].attrs.items()})
        except KeyError as e:
            raise KneeprepError(f"{path}: missing dataset or attribute {e}") from None

"""The native kneeprep deck (``.kdeck``): one HDF5 file per Model.

Layout (schema version 1; full description with a hand-editing example in
docs/native-format.md)::

    /                      attrs format="kneeprep-deck", schema_version=1, name, units (JSON)
    /provenance            attrs specimen, condition, case, kneeprep_version, created, ...
    /provenance/source_hashes   attrs <input name> = sha256
    /gravity               (3,) mm/s^2
    /meta                  attrs <key> = <text>
    /frames/<name>         array (e.g. 4x4 transforms)
    /bodies/<name>         attrs mass, fixed; com (3,), inertia (3,3), anatomical_frame (4,4);
                           surfaces/<surface>/vertices (n,3), faces (m,3)
    /materials/<name>      attrs kind, density; params/ attrs <parameter> = value
    /hex_bodies/<name>     attrs material, integration; nodes (n,3), elements (m,8),
                           element_axes (m,3,3); node_sets/, element_sets/, surfaces/ datasets
    /springs/<name>        attrs structure, law, stiffness, slack_length, linear_strain, damping,
                           tension_only, estimated, a_body, a_node, b_body, b_node;
                           a_point (3,), b_point (3,)
    /contacts/<name>       attrs master_body, master_surface, slave_body, slave_surface, law,
                           friction; params/ attrs; table (k,2) if tabular
    /amplitudes/<name>     time (k,), value (k,)
    /loads/<name>          attrs kind, body, magnitude, frame, steps (JSON list), [amplitude],
                           [relative_to]; vector, point, axis, point_b (3,)
    /steps/<name>          attrs duration, damping, output_interval, target_dt

Every group is created with HDF5 link/attribute creation-order tracking, so
lists (bodies, springs, ...) and dicts come back in the order they were
written; a group added by hand goes to the end.
"""
from __future__ import annotations

import datetime as _dt
import json
import os
from pathlib import Path

import numpy as np

from kneeprep.errors import DeckError
from kneeprep.model import model as M

FORMAT = "kneeprep-deck"
SCHEMA_VERSION = 1
SUPPORTED_SCHEMA_VERSIONS = (1,)
SUFFIXES = (".kdeck",)

#: entity groups in file order
GROUPS = ("bodies", "materials", "hex_bodies", "springs", "contacts", "amplitudes", "loads", "steps")


# ---------------------------------------------------------------------------
# writing
# ---------------------------------------------------------------------------
def write_kdeck(model: M.Model, path: str | os.PathLike, provenance: dict | None = None) -> Path:
    """Write ``model`` to a native deck (HDF5) atomically.

    Parameters
    ----------
    model : kneeprep.model.model.Model
    path : path-like
        Destination, conventionally ``<case>.kdeck``.
    provenance : dict, optional
        ``specimen``, ``condition``, ``case`` (str), ``source_hashes`` (dict name ->
        sha256), and optionally ``kneeprep_version`` and ``created`` (ISO 8601 UTC;
        defaults to now).  Other str/number keys are stored as given.

    Returns
    -------
    Path of the written file.

    Raises
    ------
    DeckError
        A name that cannot be an HDF5 group name, or a duplicated name.
    """
    import h5py

    from kneeprep import __version__
    from kneeprep.io_util import atomic_path

    prov = dict(provenance or {})
    hashes = dict(prov.pop("source_hashes", {}) or {})
    prov.setdefault("specimen", "")
    prov.setdefault("condition", "")
    prov.setdefault("case", "")
    prov.setdefault("kneeprep_version", __version__)
    prov.setdefault("created", _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"))
    _check_names(model)
    path = Path(path)
    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w", track_order=True, libver=("earliest", "v110")) as f:
            f.attrs["format"] = FORMAT
            f.attrs["schema_version"] = np.int64(SCHEMA_VERSION)
            f.attrs["name"] = str(model.name)
            f.attrs["units"] = json.dumps(M.UNITS)
            g = _group(f, "provenance")
            for k, v in prov.items():
                g.attrs[str(k)] = v if isinstance(v, (int, float)) else str(v)
            hg = _group(g, "source_hashes")
            for k, v in hashes.items():
                hg.attrs[str(k)] = str(v)
            _arr(f, "gravity", model.gravity)
            g = _group(f, "meta")
            for k, v in model.meta.items():
                g.attrs[str(k)] = str(v)
            g = _group(f, "frames")
            for k, v in model.frames.items():
                _arr(g, k, v)
            for grp in GROUPS:
                gg = _group(f, grp)
                for ent in getattr(model, grp):
                    _WRITERS[grp](_group(gg, ent.name), ent)
    return path


def _group(parent, name):
    return parent.create_group(name, track_order=True)


def _arr(parent, name, value):
    parent.create_dataset(name, data=np.asarray(value))


def _write_body(g, b: M.RigidBody):
    g.attrs["mass"] = float(b.mass)
    g.attrs["fixed"] = bool(b.fixed)
    _arr(g, "com", b.com)
    _arr(g, "inertia", b.inertia)
    _arr(g, "anatomical_frame", b.anatomical_frame)
    sg = _group(g, "surfaces")
    for sname, s in b.surfaces.items():
        ss = _group(sg, sname)
        _arr(ss, "vertices", s.vertices)
        _arr(ss, "faces", s.faces)


def _write_material(g, m: M.Material):
    g.attrs["kind"] = str(m.kind)
    g.attrs["density"] = float(m.density)
    pg = _group(g, "params")
    for k, v in m.params.items():
        pg.attrs[str(k)] = float(v)


def _write_hex(g, h: M.HexBody):
    g.attrs["material"] = str(h.material)
    g.attrs["integration"] = str(h.integration)
    _arr(g, "nodes", h.nodes)
    _arr(g, "elements", h.elements)
    _arr(g, "element_axes", h.element_axes)
    for kind in ("node_sets", "element_sets", "surfaces"):
        sg = _group(g, kind)
        for k, v in getattr(h, kind).items():
            _arr(sg, k, v)


def _write_spring(g, s: M.Spring):
    g.attrs["structure"] = str(s.structure)
    g.attrs["law"] = str(s.law)
    g.attrs["stiffness"] = float(s.stiffness)
    g.attrs["slack_length"] = float(s.slack_length)
    g.attrs["linear_strain"] = float(s.linear_strain)
    g.attrs["damping"] = float(s.damping)
    g.attrs["tension_only"] = bool(s.tension_only)
    g.attrs["estimated"] = bool(s.estimated)
    for end, e in (("a", s.a), ("b", s.b)):
        g.attrs[f"{end}_body"] = str(e.body)
        g.attrs[f"{end}_node"] = np.int64(e.node)
        _arr(g, f"{end}_point", e.point)


def _write_contact(g, c: M.ContactPair):
    g.attrs["master_body"], g.attrs["master_surface"] = str(c.master[0]), str(c.master[1])
    g.attrs["slave_body"], g.attrs["slave_surface"] = str(c.slave[0]), str(c.slave[1])
    g.attrs["law"] = str(c.law)
    g.attrs["friction"] = float(c.friction)
    pg = _group(g, "params")
    for k, v in c.params.items():
        pg.attrs[str(k)] = float(v)
    if c.table is not None:
        _arr(g, "table", c.table)


def _write_amplitude(g, a: M.Amplitude):
    _arr(g, "time", a.time)
    _arr(g, "value", a.value)


def _write_load(g, ld: M.Load):
    g.attrs["kind"] = str(ld.kind)
    g.attrs["body"] = str(ld.body)
    g.attrs["magnitude"] = float(ld.magnitude)
    g.attrs["frame"] = str(ld.frame)
    g.attrs["steps"] = json.dumps([str(s) for s in ld.steps])
    if ld.amplitude is not None:
        g.attrs["amplitude"] = str(ld.amplitude)
    if ld.relative_to is not None:
        g.attrs["relative_to"] = str(ld.relative_to)
    for k in ("vector", "point", "axis", "point_b"):
        _arr(g, k, getattr(ld, k))


def _write_step(g, s: M.Step):
    for k in ("duration", "damping", "output_interval", "target_dt"):
        g.attrs[k] = float(getattr(s, k))


_WRITERS = {"bodies": _write_body, "materials": _write_material, "hex_bodies": _write_hex,
            "springs": _write_spring, "contacts": _write_contact, "amplitudes": _write_amplitude,
            "loads": _write_load, "steps": _write_step}


def _check_names(model: M.Model):
    def ok(name, what):
        if not isinstance(name, str) or not name or "/" in name or name in (".", ".."):
            raise DeckError(f"{what} name {name!r}: must be a non-empty string without '/'")

    ok(model.name, "model")
    for grp in GROUPS:
        seen = set()
        for ent in getattr(model, grp):
            ok(ent.name, grp)
            if ent.name in seen:
                raise DeckError(f"{grp}: duplicate name {ent.name!r}")
            seen.add(ent.name)
    for b in model.bodies:
        for s in b.surfaces:
            ok(s, f"bodies/{b.name} surface")
    for h in model.hex_bodies:
        for kind in ("node_sets", "element_sets", "surfaces"):
            for s in getattr(h, kind):
                ok(s, f"hex_bodies/{h.name} {kind}")
    for k in model.frames:
        ok(k, "frames")


# ---------------------------------------------------------------------------
# reading
# ---------------------------------------------------------------------------
def read_kdeck(path: str | os.PathLike) -> M.Model:
    """Read a native deck into a Model.

    Structural problems (not an HDF5 file, wrong format tag, unknown schema
    version, a missing group, array or attribute, a value of the wrong type)
    raise :class:`DeckError` naming the file and the HDF5 path.  Semantic
    checks (references, ranges, NaN, inverted elements) are done by
    :func:`kneeprep.formats.check.check_deck`.

    Parameters
    ----------
    path : path-like

    Returns
    -------
    Model
    """
    import h5py

    path = Path(path)
    if not path.is_file():
        raise DeckError(f"{path}: no such deck file")
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise DeckError(f"{path}: not an HDF5 file ({e})") from None
    with f:
        r = _Reader(f, path)
        r.header()
        model = M.Model(name=r.attr(f, "name", str))
        model.gravity = r.array(f, "gravity")
        model.meta = {k: r.attr(r.group(f, "meta"), k, str) for k in r.group(f, "meta").attrs}
        fg = r.group(f, "frames")
        model.frames = {k: r.array(fg, k) for k in fg}
        for grp in GROUPS:
            gg = r.group(f, grp)
            setattr(model, grp, [_READERS[grp](r, r.group(gg, name), name) for name in gg])
    return model


def read_provenance(path: str | os.PathLike) -> dict:
    """The provenance attributes of a deck (``source_hashes`` as a dict)."""
    import h5py

    with h5py.File(path, "r") as f:
        r = _Reader(f, Path(path))
        r.header()
        g = r.group(f, "provenance")
        out = {k: _py(v) for k, v in g.attrs.items()}
        if "source_hashes" in g:
            out["source_hashes"] = {k: _py(v) for k, v in g["source_hashes"].attrs.items()}
        return out


def _py(v):
    if isinstance(v, bytes):
        return v.decode()
    if isinstance(v, np.generic):
        return v.item()
    return v


class _Reader:
    def __init__(self, f, path):
        self.f, self.path = f, path

    def err(self, where, msg):
        return DeckError(f"{self.path}: {where}: {msg}")

    def header(self):
        f = self.f
        fmt = _py(f.attrs.get("format"))
        if fmt != FORMAT:
            raise self.err("/", f"attribute 'format' is {fmt!r}, expected {FORMAT!r}")
        ver = _py(f.attrs.get("schema_version"))
        if ver not in SUPPORTED_SCHEMA_VERSIONS:
            raise self.err("/", f"schema_version {ver!r} is not supported (known: {SUPPORTED_SCHEMA_VERSIONS})")

    def group(self, parent, name):
        import h5py

        obj = parent.get(name)
        if obj is None:
            raise self.err(_join(parent.name, name), "missing group")
        if not isinstance(obj, h5py.Group):
            raise self.err(obj.name, "expected a group, found a dataset")
        return obj

    def array(self, parent, name, optional=False):
        import h5py

        obj = parent.get(name)
        if obj is None:
            if optional:
                return None
            raise self.err(_join(parent.name, name), "missing array")
        if not isinstance(obj, h5py.Dataset):
            raise self.err(obj.name, "expected an array, found a group")
        return np.asarray(obj[()])

    def attr(self, obj, name, typ, optional=False, default=None):
        if name not in obj.attrs:
            if optional:
                return default
            raise self.err(obj.name, f"missing attribute {name!r}")
        v = _py(obj.attrs[name])
        where = f"{obj.name} attribute {name!r}"
        if typ is str:
            if not isinstance(v, str):
                raise self.err(where, f"expected text, found {v!r}")
            return v
        if typ is bool:
            if isinstance(v, (bool, int)) and v in (0, 1):
                return bool(v)
            raise self.err(where, f"expected a boolean, found {v!r}")
        if typ is int:
            if isinstance(v, (int, float)) and not isinstance(v, bool) and float(v).is_integer():
                return int(v)
            raise self.err(where, f"expected an integer, found {v!r}")
        if typ is float:
            if isinstance(v, (int, float)) and not isinstance(v, bool):
                return float(v)
            raise self.err(where, f"expected a number, found {v!r}")
        raise AssertionError(typ)

    def num_attrs(self, g):
        return {k: self.attr(g, k, float) for k in g.attrs}


def _join(parent, name):
    return parent.rstrip("/") + "/" + name


def _read_body(r, g, name):
    sg = r.group(g, "surfaces")
    surfaces = {}
    for sname in sg:
        ss = r.group(sg, sname)
        surfaces[sname] = M.TriSurface(vertices=r.array(ss, "vertices"), faces=r.array(ss, "faces"))
    return M.RigidBody(name=name, mass=r.attr(g, "mass", float), com=r.array(g, "com"),
                       inertia=r.array(g, "inertia"), surfaces=surfaces,
                       anatomical_frame=r.array(g, "anatomical_frame"), fixed=r.attr(g, "fixed", bool))


def _read_material(r, g, name):
    return M.Material(name=name, kind=r.attr(g, "kind", str), density=r.attr(g, "density", float),
                      params=r.num_attrs(r.group(g, "params")))


def _read_hex(r, g, name):
    sets = {}
    for kind in ("node_sets", "element_sets", "surfaces"):
        sg = r.group(g, kind)
        sets[kind] = {k: r.array(sg, k) for k in sg}
    return M.HexBody(name=name, nodes=r.array(g, "nodes"), elements=r.array(g, "elements"),
                     material=r.attr(g, "material", str), element_axes=r.array(g, "element_axes"),
                     integration=r.attr(g, "integration", str), **sets)


def _read_spring(r, g, name):
    ends = [M.Endpoint(body=r.attr(g, f"{e}_body", str), point=r.array(g, f"{e}_point"),
                       node=r.attr(g, f"{e}_node", int)) for e in ("a", "b")]
    return M.Spring(name=name, structure=r.attr(g, "structure", str), law=r.attr(g, "law", str),
                    a=ends[0], b=ends[1], stiffness=r.attr(g, "stiffness", float),
                    slack_length=r.attr(g, "slack_length", float),
                    linear_strain=r.attr(g, "linear_strain", float), damping=r.attr(g, "damping", float),
                    tension_only=r.attr(g, "tension_only", bool), estimated=r.attr(g, "estimated", bool))


def _read_contact(r, g, name):
    return M.ContactPair(name=name,
                         master=(r.attr(g, "master_body", str), r.attr(g, "master_surface", str)),
                         slave=(r.attr(g, "slave_body", str), r.attr(g, "slave_surface", str)),
                         law=r.attr(g, "law", str), params=r.num_attrs(r.group(g, "params")),
                         table=r.array(g, "table", optional=True), friction=r.attr(g, "friction", float))


def _read_amplitude(r, g, name):
    return M.Amplitude(name=name, time=r.array(g, "time"), value=r.array(g, "value"))


def _read_load(r, g, name):
    steps_txt = r.attr(g, "steps", str)
    try:
        steps = json.loads(steps_txt)
        assert isinstance(steps, list) and all(isinstance(s, str) for s in steps)
    except (ValueError, AssertionError):
        raise r.err(f"{g.name} attribute 'steps'", f"expected a JSON list of step names, found {steps_txt!r}") from None
    return M.Load(name=name, kind=r.attr(g, "kind", str), body=r.attr(g, "body", str),
                  vector=r.array(g, "vector"), point=r.array(g, "point"),
                  magnitude=r.attr(g, "magnitude", float),
                  amplitude=r.attr(g, "amplitude", str, optional=True),
                  frame=r.attr(g, "frame", str), relative_to=r.attr(g, "relative_to", str, optional=True),
                  axis=r.array(g, "axis"), point_b=r.array(g, "point_b"), steps=steps)


def _read_step(r, g, name):
    return M.Step(name=name, **{k: r.attr(g, k, float) for k in
                                ("duration", "damping", "output_interval", "target_dt")})


_READERS = {"bodies": _read_body, "materials": _read_material, "hex_bodies": _read_hex,
            "springs": _read_spring, "contacts": _read_contact, "amplitudes": _read_amplitude,
            "loads": _read_load, "steps": _read_step}

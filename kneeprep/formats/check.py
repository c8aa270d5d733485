"""Validation of native decks (``kneeprep deck check FILE``) and of Models.

:func:`check_deck` first checks the file's structure against schema version 1
(every group, array, attribute, shape and dtype), then, if that is sound,
reads the Model and runs :func:`check_model` (references between entities,
index ranges, NaN/inf, signs of physical parameters, inverted hexes).
Every problem names the entity by its HDF5 path, e.g. ``springs/ACLam_1``.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from kneeprep.errors import DeckError
from kneeprep.model import model as M

# ---------------------------------------------------------------------------
# structural schema: arrays (shape pattern, dtype kinds) and attributes per entity
# shape pattern entries: int = fixed, str = named free dimension (checked for consistency)
# ---------------------------------------------------------------------------
F, I = "f", "iu"
_ARRAYS = {
    "bodies": {"com": ((3,), F), "inertia": ((3, 3), F), "anatomical_frame": ((4, 4), F)},
    "hex_bodies": {"nodes": (("n", 3), F), "elements": (("m", 8), I), "element_axes": (("m", 3, 3), F)},
    "springs": {"a_point": ((3,), F), "b_point": ((3,), F)},
    "contacts": {},
    "amplitudes": {"time": (("k",), F), "value": (("k",), F)},
    "loads": {"vector": ((3,), F), "point": ((3,), F), "axis": ((3,), F), "point_b": ((3,), F)},
    "steps": {},
    "materials": {},
}
_ATTRS = {
    "bodies": {"mass": float, "fixed": bool},
    "materials": {"kind": str, "density": float},
    "hex_bodies": {"material": str, "integration": str},
    "springs": {"structure": str, "law": str, "stiffness": float, "slack_length": float,
                "linear_strain": float, "damping": float, "tension_only": bool, "estimated": bool,
                "a_body": str, "a_node": int, "b_body": str, "b_node": int},
    "contacts": {"master_body": str, "master_surface": str, "slave_body": str, "slave_surface": str,
                 "law": str, "friction": float},
    "amplitudes": {},
    "loads": {"kind": str, "body": str, "magnitude": float, "frame": str, "steps": str},
    "steps": {"duration": float, "damping": float, "output_interval": float, "target_dt": float},
}
_SUBGROUPS = {"bodies": ("surfaces",), "materials": ("params",), "contacts": ("params",),
              "hex_bodies": ("node_sets", "element_sets", "surfaces")}

MATERIAL_PARAMS = {
    "rigid": (),
    "linear_elastic": ("E", "nu"),
    "neo_hookean": ("C10", "D1"),
    "orthotropic_fung": ("E1", "E2", "E3", "nu12", "nu13", "nu23", "G12", "G13", "G23", "c"),
}
LOAD_KINDS = ("force", "torque", "prescribed_rotation", "prescribed_translation", "actuator")
CONTACT_PARAMS = {"linear": ("stiffness",), "exponential": ("p0", "c0"), "tabular": ()}

#: corner i of a C3D8 hex and its three edge neighbours, ordered so that
#: det[x_a - x_i, x_b - x_i, x_c - x_i] > 0 for a correctly oriented element
HEX_CORNERS = np.array([[0, 1, 3, 4], [1, 2, 0, 5], [2, 3, 1, 6], [3, 0, 2, 7],
                        [4, 7, 5, 0], [5, 4, 6, 1], [6, 5, 7, 2], [7, 6, 4, 3]])


def check_deck(path: str | os.PathLike) -> list[str]:
    """Validate a native deck file.

    Parameters
    ----------
    path : path-like
        A ``.kdeck`` file.

    Returns
    -------
    list of str
        One message per problem, each naming the entity (HDF5 path) and what is
        wrong; empty when the deck is valid.
    """
    import h5py

    path = Path(path)
    if not path.is_file():
        return [f"{path}: no such file"]
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        return [f"{path}: not an HDF5 file ({e})"]
    with f:
        problems = _check_structure(f)
    if problems:
        return problems
    from kneeprep.formats.native import read_kdeck

    try:
        model = read_kdeck(path)
    except DeckError as e:
        return [str(e)]
    return check_model(model)


def _check_structure(f) -> list[str]:
    import h5py

    from kneeprep.formats.native import FORMAT, GROUPS, SUPPORTED_SCHEMA_VERSIONS, _py

    out: list[str] = []
    fmt = _py(f.attrs.get("format"))
    if fmt != FORMAT:
        out.append(f"/: attribute 'format' is {fmt!r}, expected {FORMAT!r}")
        return out
    ver = _py(f.attrs.get("schema_version"))
    if ver not in SUPPORTED_SCHEMA_VERSIONS:
        out.append(f"/: schema_version {ver!r} unknown (this kneeprep reads {list(SUPPORTED_SCHEMA_VERSIONS)})")
        return out
    if not isinstance(_py(f.attrs.get("name")), str):
        out.append("/: missing text attribute 'name'")
    _check_array(f, "gravity", (3,), F, out, {})
    for g in ("meta", "frames", "provenance") + GROUPS:
        if not isinstance(f.get(g), h5py.Group):
            out.append(f"{g}: missing group")
    for grp in GROUPS:
        gg = f.get(grp)
        if not isinstance(gg, h5py.Group):
            continue
        for name, ent in gg.items():
            where = f"{grp}/{name}"
            if not isinstance(ent, h5py.Group):
                out.append(f"{where}: expected a group, found a dataset")
                continue
            dims: dict = {}
            for arr, (shape, kinds) in _ARRAYS[grp].items():
                _check_array(ent, arr, shape, kinds, out, dims, where)
            for a, typ in _ATTRS[grp].items():
                _check_attr(ent, a, typ, out, where)
            for sub in _SUBGROUPS.get(grp, ()):
                sg = ent.get(sub)
                if not isinstance(sg, h5py.Group):
                    out.append(f"{where}/{sub}: missing group")
                    continue
                _check_subgroup(grp, sub, sg, out, f"{where}/{sub}", dims)
            if grp == "contacts" and "table" in ent:
                _check_array(ent, "table", ("k", 2), F, out, {}, where)
            if grp == "loads":
                for a in ("amplitude", "relative_to"):
                    if a in ent.attrs:
                        _check_attr(ent, a, str, out, where)
    return out


def _check_subgroup(grp, sub, sg, out, where, dims):
    import h5py

    if sub == "params":
        for k in sg.attrs:
            _check_attr(sg, k, float, out, where)
        return
    for k, obj in sg.items():
        if grp == "bodies":  # surfaces/<name>/{vertices, faces}
            if not isinstance(obj, h5py.Group):
                out.append(f"{where}/{k}: expected a group with vertices and faces")
                continue
            d: dict = {}
            _check_array(obj, "vertices", ("n", 3), F, out, d, f"{where}/{k}")
            _check_array(obj, "faces", ("m", 3), I, out, d, f"{where}/{k}")
        else:
            shape = {"node_sets": ("k",), "element_sets": ("k",), "surfaces": ("k", 2)}[sub]
            _check_array(sg, k, shape, I, out, {}, where)


def _check_array(parent, name, shape, kinds, out, dims, where=""):
    import h5py

    label = f"{where}/{name}" if where else name
    obj = parent.get(name)
    if obj is None:
        out.append(f"{label}: missing array")
        return
    if not isinstance(obj, h5py.Dataset):
        out.append(f"{label}: expected an array, found a group")
        return
    if obj.dtype.kind not in kinds:
        want = "float" if kinds == F else "integer"
        out.append(f"{label}: dtype {obj.dtype} is not {want}")
    if len(obj.shape) != len(shape):
        out.append(f"{label}: shape {obj.shape}, expected {_fmt_shape(shape)}")
        return
    for got, want in zip(obj.shape, shape):
        if isinstance(want, int):
            if got != want:
                out.append(f"{label}: shape {obj.shape}, expected {_fmt_shape(shape)}")
                return
        else:
            if want in dims and dims[want][0] != got:
                out.append(f"{label}: shape {obj.shape} does not match {dims[want][1]} "
                           f"({want} = {dims[want][0]})")
                return
            dims.setdefault(want, (got, label))


def _fmt_shape(shape):
    return "(" + ", ".join(str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"


def _check_attr(obj, name, typ, out, where):
    from kneeprep.formats.native import _py

    if name not in obj.attrs:
        out.append(f"{where}: missing attribute {name!r}")
        return
    v = _py(obj.attrs[name])
    ok = {str: isinstance(v, str),
          bool: isinstance(v, (bool, int)) and v in (0, 1),
          int: isinstance(v, (int, float)) and not isinstance(v, bool) and float(v).is_integer(),
          float: isinstance(v, (int, float)) and not isinstance(v, bool)}[typ]
    if not ok:
        out.append(f"{where}: attribute {name!r} = {v!r} is not {typ.__name__}")


# ---------------------------------------------------------------------------
# semantic checks on a Model
# ---------------------------------------------------------------------------
def check_model(model: M.Model) -> list[str]:
    """Semantic validation of a Model.

    Checks names (unique per kind; rigid and hex body names distinct), every
    reference (materials, bodies, surfaces, node sets, amplitudes, steps),
    index ranges (elements, sets, spring nodes), finite values, signs (mass,
    stiffness, moduli, durations) and element orientation (every corner
    Jacobian of every hex positive).

    Returns
    -------
    list of str
        Problems, each prefixed by the entity path (``springs/<name>`` ...).
    """
    out: list[str] = []
    _names(model, out)
    rigid = {b.name: b for b in model.bodies}
    hexes = {h.name: h for h in model.hex_bodies}
    mats = {m.name: m for m in model.materials}
    amps = {a.name for a in model.amplitudes}
    steps = {s.name for s in model.steps}
    _finite("gravity", model.gravity, out, (3,))
    for b in model.bodies:
        w = f"bodies/{b.name}"
        _finite(f"{w}/com", b.com, out, (3,))
        _finite(f"{w}/inertia", b.inertia, out, (3, 3))
        _finite(f"{w}/anatomical_frame", b.anatomical_frame, out, (4, 4))
        _scalar(f"{w}: mass", b.mass, out, positive=not b.fixed, nonneg=True)
        I3 = np.asarray(b.inertia, float)
        if not b.fixed and I3.shape == (3, 3) and np.all(np.isfinite(I3)):
            if not np.allclose(I3, I3.T, rtol=1e-9, atol=1e-12 * max(1.0, abs(I3).max())):
                out.append(f"{w}/inertia: not symmetric")
            elif np.linalg.eigvalsh(I3).min() <= 0:
                out.append(f"{w}/inertia: not positive definite (eigenvalues {np.linalg.eigvalsh(I3)})")
        for sn, s in b.surfaces.items():
            ws = f"{w}/surfaces/{sn}"
            v = _finite(f"{ws}/vertices", s.vertices, out, (None, 3))
            fc = np.asarray(s.faces)
            if v is not None and fc.ndim == 2 and fc.size:
                if fc.min() < 0 or fc.max() >= len(v):
                    out.append(f"{ws}/faces: vertex index out of range 0..{len(v) - 1} "
                               f"(min {fc.min()}, max {fc.max()})")
    for m in model.materials:
        w = f"materials/{m.name}"
        if m.kind not in MATERIAL_PARAMS:
            out.append(f"{w}: unknown kind {m.kind!r} (known: {', '.join(MATERIAL_PARAMS)})")
            continue
        _scalar(f"{w}: density", m.density, out, positive=m.kind != "rigid", nonneg=True)
        for p in MATERIAL_PARAMS[m.kind]:
            if p not in m.params:
                out.append(f"{w}: missing parameter {p!r}")
            elif p.startswith(("E", "G", "C", "D", "c")):
                _scalar(f"{w}: {p}", m.params[p], out, positive=True)
            else:
                _scalar(f"{w}: {p}", m.params[p], out)
        if m.kind == "linear_elastic" and "nu" in m.params and not -1 < m.params["nu"] < 0.5:
            out.append(f"{w}: nu = {m.params['nu']} outside (-1, 0.5)")
    for h in model.hex_bodies:
        _check_hex(h, mats, out)
    for s in model.springs:
        _check_spring(s, rigid, hexes, out)
    for c in model.contacts:
        _check_contact(c, rigid, hexes, out)
    for a in model.amplitudes:
        w = f"amplitudes/{a.name}"
        t = _finite(f"{w}/time", a.time, out, (None,))
        v = _finite(f"{w}/value", a.value, out, (None,))
        if t is not None and v is not None:
            if len(t) != len(v):
                out.append(f"{w}: time has {len(t)} points, value {len(v)}")
            if len(t) == 0:
                out.append(f"{w}: no points")
            elif np.any(np.diff(t) < 0):
                out.append(f"{w}/time: not non-decreasing")
    for ld in model.loads:
        _check_load(ld, rigid, amps, steps, out)
    for s in model.steps:
        w = f"steps/{s.name}"
        _scalar(f"{w}: duration", s.duration, out, positive=True)
        _scalar(f"{w}: output_interval", s.output_interval, out, positive=True)
        _scalar(f"{w}: damping", s.damping, out, nonneg=True)
        _scalar(f"{w}: target_dt", s.target_dt, out, nonneg=True)
    for k, v in model.frames.items():
        _finite(f"frames/{k}", v, out)
    return out


def _names(model, out):
    from kneeprep.formats.native import GROUPS

    for grp in GROUPS:
        seen = set()
        for e in getattr(model, grp):
            if e.name in seen:
                out.append(f"{grp}/{e.name}: duplicate name")
            seen.add(e.name)
    both = {b.name for b in model.bodies} & {h.name for h in model.hex_bodies}
    for n in sorted(both):
        out.append(f"hex_bodies/{n}: name also used by a rigid body")


def _finite(label, arr, out, shape=None):
    a = np.asarray(arr)
    if a.dtype.kind not in "fiu":
        out.append(f"{label}: dtype {a.dtype} is not numeric")
        return None
    if shape is not None and (a.ndim != len(shape) or any(w is not None and g != w for g, w in zip(a.shape, shape))):
        out.append(f"{label}: shape {a.shape}, expected {tuple('n' if s is None else s for s in shape)}")
        return None
    bad = ~np.isfinite(a)
    if bad.any():
        idx = np.argwhere(bad)[:3].tolist()
        out.append(f"{label}: {int(bad.sum())} NaN/inf value(s), first at index {idx}")
        return None
    return a


def _scalar(label, v, out, positive=False, nonneg=False):
    try:
        x = float(v)
    except (TypeError, ValueError):
        out.append(f"{label} = {v!r} is not a number")
        return
    if not np.isfinite(x):
        out.append(f"{label} is {x} (NaN/inf)")
    elif positive and x <= 0:
        out.append(f"{label} = {x} must be > 0")
    elif nonneg and x < 0:
        out.append(f"{label} = {x} must be >= 0")


def hex_corner_jacobians(nodes: np.ndarray, elements: np.ndarray) -> np.ndarray:
    """Corner Jacobian determinants of hex8 elements.

    Parameters
    ----------
    nodes : (n, 3) float, mm
    elements : (m, 8) int, C3D8 node order

    Returns
    -------
    (m, 8) float, mm^3: det of the three edge vectors at each corner
    (positive for a correctly oriented, non-inverted element).
    """
    x = np.asarray(nodes, float)[np.asarray(elements)]  # (m, 8, 3)
    c = x[:, HEX_CORNERS[:, 0]]
    e1 = x[:, HEX_CORNERS[:, 1]] - c
    e2 = x[:, HEX_CORNERS[:, 2]] - c
    e3 = x[:, HEX_CORNERS[:, 3]] - c
    return np.einsum("mci,mci->mc", np.cross(e1, e2), e3)


def _check_hex(h, mats, out):
    w = f"hex_bodies/{h.name}"
    if h.material not in mats:
        out.append(f"{w}: unknown material {h.material!r}")
    if h.integration not in ("reduced", "full"):
        out.append(f"{w}: integration {h.integration!r} is not 'reduced' or 'full'")
    x = _finite(f"{w}/nodes", h.nodes, out, (None, 3))
    el = np.asarray(h.elements)
    n = len(x) if x is not None else None
    el_ok = False
    if el.ndim != 2 or el.shape[1] != 8 or el.dtype.kind not in "iu":
        out.append(f"{w}/elements: shape {el.shape} dtype {el.dtype}, expected (m, 8) integer")
    elif n is not None and el.size:
        bad = np.argwhere((el < 0) | (el >= n))
        if len(bad):
            out.append(f"{w}/elements: {len(bad)} node index(es) out of range 0..{n - 1}, "
                       f"first in element {bad[0][0]} (value {el[tuple(bad[0])]})")
        else:
            el_ok = True
    m = len(el) if el.ndim == 2 else 0
    ax = _finite(f"{w}/element_axes", h.element_axes, out, (m, 3, 3))
    if ax is not None and m:
        err = np.abs(np.einsum("mij,mkj->mik", ax, ax) - np.eye(3)).max(axis=(1, 2))
        bad = np.flatnonzero(err > 1e-6)
        if len(bad):
            out.append(f"{w}/element_axes: {len(bad)} element(s) with non-orthonormal axes, first element {bad[0]}")
        det = np.linalg.det(ax)
        bad = np.flatnonzero(det < 0)
        if len(bad):
            out.append(f"{w}/element_axes: {len(bad)} element(s) with left-handed axes, first element {bad[0]}")
    if el_ok:
        jac = hex_corner_jacobians(x, el)
        bad = np.flatnonzero((jac <= 0).any(axis=1))
        if len(bad):
            e = bad[0]
            out.append(f"{w}/elements: {len(bad)} inverted element(s) (non-positive corner Jacobian), "
                       f"first element {e} corner {int(np.argmin(jac[e]))} (det {jac[e].min():.4g} mm^3)")
    for kind, limit in (("node_sets", n), ("element_sets", m)):
        for k, v in getattr(h, kind).items():
            a = np.asarray(v)
            if a.ndim != 1 or a.dtype.kind not in "iu":
                out.append(f"{w}/{kind}/{k}: shape {a.shape} dtype {a.dtype}, expected (k,) integer")
            elif limit is not None and a.size and (a.min() < 0 or a.max() >= limit):
                out.append(f"{w}/{kind}/{k}: index out of range 0..{limit - 1} (min {a.min()}, max {a.max()})")
    for k, v in h.surfaces.items():
        a = np.asarray(v)
        if a.ndim != 2 or a.shape[1] != 2 or a.dtype.kind not in "iu":
            out.append(f"{w}/surfaces/{k}: shape {a.shape} dtype {a.dtype}, expected (k, 2) integer")
        elif a.size:
            if a[:, 0].min() < 0 or a[:, 0].max() >= m:
                out.append(f"{w}/surfaces/{k}: element index out of range 0..{m - 1}")
            if a[:, 1].min() < 0 or a[:, 1].max() > 5:
                out.append(f"{w}/surfaces/{k}: face index outside 0..5")


def _endpoint(label, e, rigid, hexes, out):
    p = _finite(f"{label}_point", e.point, out, (3,))
    if e.body in rigid:
        if e.node != -1:
            out.append(f"{label}: node {e.node} given for rigid body {e.body!r} (use -1)")
    elif e.body in hexes:
        h = hexes[e.body]
        nn = len(np.asarray(h.nodes))
        if not 0 <= e.node < nn:
            out.append(f"{label}: node {e.node} out of range 0..{nn - 1} of hex body {e.body!r}")
        elif p is not None and not np.allclose(p, np.asarray(h.nodes)[e.node], atol=1e-6):
            out.append(f"{label}: point {p.tolist()} differs from node {e.node} of {e.body!r}")
    else:
        out.append(f"{label}: unknown body {e.body!r}")
    return p


def _check_spring(s, rigid, hexes, out):
    w = f"springs/{s.name}"
    if s.law not in ("blankevoort", "linear"):
        out.append(f"{w}: unknown law {s.law!r}")
    _scalar(f"{w}: stiffness", s.stiffness, out, nonneg=True)
    _scalar(f"{w}: slack_length", s.slack_length, out, positive=s.law == "blankevoort", nonneg=True)
    _scalar(f"{w}: damping", s.damping, out, nonneg=True)
    if s.law == "blankevoort":
        _scalar(f"{w}: linear_strain", s.linear_strain, out, positive=True)
    pa = _endpoint(f"{w}/a", s.a, rigid, hexes, out)
    pb = _endpoint(f"{w}/b", s.b, rigid, hexes, out)
    if pa is not None and pb is not None and np.linalg.norm(pa - pb) == 0:
        out.append(f"{w}: zero length at the reference pose (a_point == b_point)")
    if s.a.body == s.b.body and s.a.body in rigid:
        out.append(f"{w}: both ends on the same rigid body {s.a.body!r}")


def _check_contact(c, rigid, hexes, out):
    w = f"contacts/{c.name}"
    mb, ms = c.master
    if mb not in rigid:
        out.append(f"{w}: master body {mb!r} is not a rigid body")
    elif ms not in rigid[mb].surfaces:
        out.append(f"{w}: rigid body {mb!r} has no surface {ms!r}")
    sb, ss = c.slave
    if sb in rigid:
        if ss not in rigid[sb].surfaces:
            out.append(f"{w}: rigid body {sb!r} has no surface {ss!r}")
    elif sb in hexes:
        if ss not in hexes[sb].node_sets:   # the contract: a hex slave is a node set
            out.append(f"{w}: hex body {sb!r} has no node set {ss!r}"
                       + (" (it is a face surface; contact slaves on hex bodies are node sets)"
                          if ss in hexes[sb].surfaces else ""))
    else:
        out.append(f"{w}: unknown slave body {sb!r}")
    if c.law not in CONTACT_PARAMS:
        out.append(f"{w}: unknown law {c.law!r}")
    else:
        for p in CONTACT_PARAMS[c.law]:
            if p not in c.params:
                out.append(f"{w}: missing parameter {p!r} for law {c.law!r}")
            else:
                _scalar(f"{w}: {p}", c.params[p], out, positive=True)
        if c.law == "tabular":
            if c.table is None:
                out.append(f"{w}: tabular law without a table")
            else:
                t = _finite(f"{w}/table", c.table, out, (None, 2))
                if t is not None:
                    if len(t) < 2:
                        out.append(f"{w}/table: needs at least 2 points")
                    elif np.any(np.diff(t[:, 0]) <= 0):
                        out.append(f"{w}/table: overclosure column not strictly increasing")
                    if len(t) and np.any(t[:, 1] < 0):
                        out.append(f"{w}/table: negative pressure")
    _scalar(f"{w}: friction", c.friction, out, nonneg=True)


def _check_load(ld, rigid, amps, steps, out):
    w = f"loads/{ld.name}"
    if ld.kind not in LOAD_KINDS:
        out.append(f"{w}: unknown kind {ld.kind!r}")
    if ld.body not in rigid:
        out.append(f"{w}: unknown rigid body {ld.body!r}")
    if ld.amplitude is not None and ld.amplitude not in amps:
        out.append(f"{w}: unknown amplitude {ld.amplitude!r}")
    if ld.relative_to is not None and ld.relative_to not in rigid:
        out.append(f"{w}: unknown relative_to body {ld.relative_to!r}")
    if ld.kind == "actuator" and ld.relative_to is None:
        out.append(f"{w}: actuator needs relative_to (the body of point_b)")
    if ld.frame != "global" and ld.frame not in rigid:
        out.append(f"{w}: frame {ld.frame!r} is neither 'global' nor a rigid body")
    for s in ld.steps:
        if s not in steps:
            out.append(f"{w}: unknown step {s!r}")
    _scalar(f"{w}: magnitude", ld.magnitude, out)
    for k in ("vector", "point", "axis", "point_b"):
        _finite(f"{w}/{k}", getattr(ld, k), out, (3,))
    if ld.kind.startswith("prescribed"):
        ax = np.asarray(ld.axis, float)
        if ax.shape == (3,) and np.all(np.isfinite(ax)) and abs(np.linalg.norm(ax) - 1) > 1e-6:
            out.append(f"{w}/axis: not a unit vector (norm {np.linalg.norm(ax):.6g})")

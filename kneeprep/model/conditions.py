"""Conditions as data: intact, ACL-deficient, graded PCL, scaled muscle loads, any structure
removed or scaled by name, and sweeps producing one condition per value.

A target is, in this order: a group keyword (``ACL`` -> ACLam + ACLpl, ``PCL`` -> PCLal + PCLpm,
``hamstrings``, ``quadriceps``), a spring ``structure`` or spring ``name``, a load name (or
``<target>_*`` prefix), a hex body (meniscus: removed with its springs and contact pairs) or a
contact pair name.  A target that matches nothing is an error, except the load-group keywords
``hamstrings`` / ``quadriceps`` whose factor is recorded in ``model.meta`` for load cases built
afterwards.
"""
from __future__ import annotations

import copy

from ..errors import KneeprepError
from .model import Model
from .params import ConditionChange, ConditionParams

GROUPS = {"ACL": ("ACLam", "ACLpl"), "PCL": ("PCLal", "PCLpm")}
LOAD_GROUPS = ("hamstrings", "quadriceps")


def _preset_changes(c: ConditionParams) -> list[ConditionChange]:
    if c.preset in (None, "intact"):
        return []
    if c.preset == "acl_deficient":
        return [ConditionChange(target="ACL", action="remove")]
    if c.preset == "pcl_residual":
        return [ConditionChange(target="PCL", action="scale", factor=float(c.value))]
    if c.preset == "hamstrings":
        return [ConditionChange(target="hamstrings", action="scale", factor=float(c.value))]
    raise KneeprepError(f"condition {c.name}: unknown preset {c.preset!r}")


def _fmt(v: float) -> str:
    return f"{v:g}".replace("-", "m")


def expand_conditions(conds: list[ConditionParams]) -> list[ConditionParams]:
    """Expand sweeps into one condition per value (named ``<name>_<value>``); names must be unique.

    A preset pcl_residual / hamstrings with ``sweep_values`` sweeps its ``value``; otherwise
    ``sweep_target`` is scaled by each value (after the preset and changes)."""
    out = []
    for c in conds:
        if not c.sweep_values:
            out.append(c)
            continue
        for v in c.sweep_values:
            if c.sweep_target is None:
                out.append(c.model_copy(update={"name": f"{c.name}_{_fmt(v)}", "value": float(v), "sweep_values": []}))
            else:
                ch = list(c.changes) + [ConditionChange(target=c.sweep_target, action="scale", factor=float(v))]
                out.append(c.model_copy(update={"name": f"{c.name}_{_fmt(v)}", "changes": ch, "sweep_values": [],
                                                "sweep_target": None}))
    names = [c.name for c in out]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise KneeprepError(f"conditions: duplicate condition name(s) {dup}")
    return out


def _apply_change(m: Model, ch: ConditionChange, cond: str) -> None:
    targets = GROUPS.get(ch.target, (ch.target,))
    hit = False
    if ch.action == "remove":
        n0 = len(m.springs)
        m.springs = [s for s in m.springs if s.structure not in targets and s.name not in targets]
        hit |= len(m.springs) != n0
    else:
        for s in m.springs:
            if s.structure in targets or s.name in targets:
                s.stiffness *= ch.factor
                hit = True
    # loads by name or prefix
    def lmatch(name):
        return any(name == t or name.startswith(t + "_") for t in targets)
    load_hit = False
    if ch.action == "remove":
        n0 = len(m.loads)
        m.loads = [ld for ld in m.loads if not lmatch(ld.name)]
        load_hit = len(m.loads) != n0
    else:
        for ld in m.loads:
            if lmatch(ld.name):
                if ld.kind not in ("force", "torque", "actuator"):
                    raise KneeprepError(f"condition {cond}: cannot scale kinematic load {ld.name!r}")
                ld.magnitude *= ch.factor
                load_hit = True
    hit |= load_hit
    hexes = [h.name for h in m.hex_bodies if h.name in targets]
    if hexes:
        if ch.action != "remove":
            raise KneeprepError(f"condition {cond}: hex body {hexes[0]!r} can only be removed, not scaled")
        m.hex_bodies = [h for h in m.hex_bodies if h.name not in hexes]
        m.springs = [s for s in m.springs if s.a.body not in hexes and s.b.body not in hexes]
        m.contacts = [c for c in m.contacts if c.slave[0] not in hexes and c.master[0] not in hexes]
        hit = True
    pairs = [c for c in m.contacts if c.name in targets]
    if pairs:
        if ch.action == "remove":
            m.contacts = [c for c in m.contacts if c.name not in targets]
        else:
            for c in pairs:
                if c.law == "linear":
                    c.params["stiffness"] *= ch.factor
                elif c.law == "exponential":
                    c.params["p0"] *= ch.factor
                else:
                    c.table[:, 1] *= ch.factor
        hit = True
    if ch.target in LOAD_GROUPS and not load_hit:  # no such load yet: record for cases built later
        key = f"scale_{ch.target}"
        m.meta[key] = repr(float(m.meta.get(key, 1.0)) * (0.0 if ch.action == "remove" else ch.factor))
        hit = True
    if not hit:
        known = sorted({s.structure for s in m.springs}) + sorted(GROUPS) + list(LOAD_GROUPS)
        raise KneeprepError(f"condition {cond}: unknown target {ch.target!r} (no spring, structure, load, hex body "
                            f"or contact pair of that name); known structures/groups: {', '.join(known)}")


def apply_condition(model: Model, cond: ConditionParams) -> Model:
    """A deep copy of ``model`` with the condition's preset and changes applied.

    Records ``meta['condition']``.  Raises KneeprepError for an unknown target or a sweep that
    was not expanded (call :func:`expand_conditions` first)."""
    if cond.sweep_values:
        raise KneeprepError(f"condition {cond.name}: has sweep_values; expand it with expand_conditions() first")
    m = copy.deepcopy(model)
    for ch in _preset_changes(cond) + list(cond.changes):
        _apply_change(m, ch, cond.name)
    m.meta["condition"] = cond.name
    return m

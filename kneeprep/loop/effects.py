"""The library of effects a model may lack.

An effect is a small, named model extension with a few parameters, each with a
unit, a prior range and a *null* value at which the effect is absent.  It acts
either on the Model before it is solved (``apply_model``) or on the simulated
kinematics table afterwards (``apply_output``: measurement artefacts such as a
frame offset or a time lag).

Adding an effect = writing one function and registering it::

    @register(Effect(name="my_effect", description="...", acts_on=("tf_anterior_mm",),
                     params=(Param("delta", "mm", -5, 5, 0.0),)))
    def _my_effect(model, values, target):
        ...  # return a changed copy of the model
        return model

(see docs/loop.md).  ``target`` is the effect's target (a ligament name for
per-structure effects, None otherwise).
"""
from __future__ import annotations

import copy
from dataclasses import dataclass, field, replace
from typing import Callable, Literal

import numpy as np

from ..errors import KneeprepError
from ..model.model import Model


@dataclass(frozen=True)
class Param:
    name: str
    unit: str
    lo: float
    hi: float
    null: float
    step: float | None = None  # finite-difference step; default 5 % of the prior range
    start: float | None = None  # discrete effects: the value first tried when switched on (default: null)

    def fd_step(self) -> float:
        return self.step if self.step is not None else 0.05 * (self.hi - self.lo)


@dataclass(frozen=True)
class Effect:
    name: str
    description: str
    params: tuple[Param, ...]
    kind: Literal["model", "output"] = "model"
    acts_on: tuple[str, ...] = ()
    target: str | None = None
    apply: Callable | None = field(default=None, compare=False)
    # discrete: present or absent (e.g. menisci, a missing structure).  Absent = not applied at
    # all, which no parameter value reproduces; when present its parameters start at
    # Param.start.  The switch counts as one more parameter in the selection penalty.
    discrete: bool = False

    @property
    def key(self) -> str:
        return f"{self.name}:{self.target}" if self.target else self.name

    def null_values(self) -> np.ndarray:
        return np.array([p.null for p in self.params], float)

    def start_values(self) -> np.ndarray:
        """Where the sensitivities are taken: the null, or for a discrete effect its start."""
        if not self.discrete:
            return self.null_values()
        return np.array([p.null if p.start is None else p.start for p in self.params], float)

    @property
    def n_params(self) -> int:
        """Parameters counted by the selection penalty (BIC): the continuous ones plus the
        present/absent switch of a discrete effect."""
        return len(self.params) + (1 if self.discrete else 0)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return np.array([p.lo for p in self.params]), np.array([p.hi for p in self.params])

    def with_target(self, target: str) -> "Effect":
        return replace(self, target=target)


REGISTRY: dict[str, Effect] = {}


def register(effect: Effect):
    def deco(fn):
        REGISTRY[effect.name] = replace(effect, apply=fn)
        return fn
    return deco


def apply_effects(model: Model, effects: list[tuple[Effect, np.ndarray]]) -> Model:
    """A copy of ``model`` with the model-kind effects applied (output-kind ones are skipped)."""
    m = copy.deepcopy(model)
    for eff, values in effects:
        if eff.kind == "model":
            m = eff.apply(m, np.asarray(values, float), eff.target)
    return m


def apply_output_effects(table: dict, effects: list[tuple[Effect, np.ndarray]]) -> dict:
    t = {k: np.array(v, float, copy=True) for k, v in table.items()}
    for eff, values in effects:
        if eff.kind == "output":
            t = eff.apply(t, np.asarray(values, float), eff.target)
    return t


def _springs_of(model: Model, structure: str):
    sp = [s for s in model.springs if s.structure == structure]
    if not sp:
        known = sorted({s.structure for s in model.springs})
        raise KneeprepError(f"effect target {structure!r}: no such structure in model {model.name!r} (known: {known})")
    return sp


# -- model effects ------------------------------------------------------------
@register(Effect("reference_strain_offset", "Offset of one ligament's reference strain (slack length L0 -> L0/(1+d))",
                 (Param("delta_strain", "-", -0.08, 0.08, 0.0, 0.01),)))
def _ref_strain(model: Model, v: np.ndarray, target: str | None) -> Model:
    for s in _springs_of(model, target):
        s.slack_length = s.slack_length / (1.0 + v[0])
    return model


@register(Effect("ligament_stiffness_scale", "Scale of one ligament's stiffness",
                 (Param("scale", "-", 0.3, 3.0, 1.0, 0.1),)))
def _lig_stiff(model: Model, v: np.ndarray, target: str | None) -> Model:
    for s in _springs_of(model, target):
        s.stiffness = s.stiffness * v[0]
    return model


@register(Effect("ligament_damping", "Viscous damping of all ligaments (c_d, s, Blankevoort/OpenSim form)",
                 (Param("c_d", "s", 0.0, 0.05, 0.0, 0.003),),
                 acts_on=("tf_valgus_deg", "tf_external_deg", "tf_lateral_mm", "tf_anterior_mm", "tf_superior_mm")))
def _lig_damping(model: Model, v: np.ndarray, target: str | None) -> Model:
    for s in model.springs:
        if s.law == "blankevoort":
            s.damping = float(v[0])
    return model


@register(Effect("contact_stiffness_scale", "Scale of every contact pair's pressure-overclosure stiffness",
                 (Param("scale", "-", 0.25, 4.0, 1.0, 0.1),)))
def _contact(model: Model, v: np.ndarray, target: str | None) -> Model:
    for c in model.contacts:
        if c.law == "linear":
            c.params["stiffness"] = c.params["stiffness"] * v[0]
        elif c.law == "exponential":
            c.params["p0"] = c.params["p0"] * v[0]
        elif c.table is not None:
            c.table = c.table * np.array([1.0, v[0]])
    return model


@register(Effect("contact_friction", "Coulomb friction of every contact pair",
                 (Param("mu", "-", 0.0, 0.3, 0.0, 0.02),)))
def _friction(model: Model, v: np.ndarray, target: str | None) -> Model:
    for c in model.contacts:
        c.friction = float(v[0])
    return model


@register(Effect("attachment_shift", "Shift of one ligament's tibial attachments along the anterior axis (model x)",
                 (Param("shift", "mm", -5.0, 5.0, 0.0, 0.5),)))
def _attach(model: Model, v: np.ndarray, target: str | None) -> Model:
    for s in _springs_of(model, target):
        s.b.point = np.asarray(s.b.point, float) + np.array([v[0], 0.0, 0.0])
    return model


@register(Effect("gravity", "Gravity on the limb (g in mm/s^2 along -model y, superior axis)",
                 (Param("g", "mm/s^2", 0.0, 9810.0, 0.0, 981.0),)))
def _gravity(model: Model, v: np.ndarray, target: str | None) -> Model:
    model.gravity = np.array([0.0, -v[0], 0.0])
    return model


MENISCI = ("medial_meniscus", "lateral_meniscus")


@register(Effect("menisci", "Menisci present (hex bodies from the mesh stage, horn and periphery springs, "
                 "meniscus-cartilage contact); horn_scale scales the horn attachment modulus (600 MPa)",
                 (Param("horn_scale", "-", 0.25, 4.0, 1.0, 0.25, start=1.0),), discrete=True,
                 acts_on=("tf_valgus_deg", "tf_external_deg", "tf_lateral_mm", "tf_anterior_mm", "tf_superior_mm")))
def _menisci(model: Model, v: np.ndarray, target: str | None) -> Model:
    """Needs ``model.meta['meniscus_meshes']`` (meniscus name -> .vtu of the mesh stage; the
    loop sets it from OUT/mesh/); ``model.meta['meniscus_target_dt']`` [s], if set, is the
    mass-scaling target step given to every step that has none (the menisci's own stable
    step is far below the rigid model's)."""
    from ..model.menisci import add_menisci
    from ..model.params import ContactParams, MenisciParams
    have = [h.name for h in model.hex_bodies if h.name in MENISCI]
    if have:
        raise KneeprepError(f"effect menisci: model {model.name!r} already has {have}")
    meshes = model.meta.get("meniscus_meshes")
    if not meshes or any(m not in meshes for m in MENISCI):
        raise KneeprepError(f"effect menisci: model {model.name!r} has no meniscus hex meshes in "
                            f"meta['meniscus_meshes'] (expected {list(MENISCI)}; run the mesh stage)")
    p = MenisciParams(enabled=True)
    p = p.model_copy(update={"horn_modulus": p.horn_modulus * float(v[0])})
    add_menisci(model, p, {k: meshes[k] for k in MENISCI}, ContactParams())
    tdt = float(model.meta.get("meniscus_target_dt", 0.0) or 0.0)
    for st in model.steps:
        if tdt > 0 and st.target_dt == 0:
            st.target_dt = tdt
    return model


# -- measurement artefacts ---------------------------------------------------------
_TRANSLATIONS = ("tf_lateral_mm", "tf_anterior_mm", "tf_superior_mm")
_ROTATIONS = ("tf_flexion_deg", "tf_valgus_deg", "tf_external_deg")


@register(Effect("frame_offset", "Rigid offset between measured and model bone frames (small-angle, per GS DOF)",
                 tuple(Param(f"d_{d}", "mm" if d.endswith("_mm") else "deg", -5.0, 5.0, 0.0, 0.5)
                       for d in _ROTATIONS + _TRANSLATIONS), kind="output",
                 acts_on=_ROTATIONS + _TRANSLATIONS))
def _frame_offset(table: dict, v: np.ndarray, target: str | None) -> dict:
    for d, dv in zip(_ROTATIONS + _TRANSLATIONS, v):
        if d in table:
            table[d] = table[d] + dv
    return table


_PF = ("pf_flexion_deg", "pf_lateral_tilt_deg", "pf_lateral_spin_deg", "pf_lateral_mm", "pf_anterior_mm",
       "pf_superior_mm")


@register(Effect("patellar_frame_offset", "Rigid offset between measured and model patellar frames "
                 "(small-angle, per PF Grood-Suntay DOF)",
                 tuple(Param(f"d_{d}", "mm" if d.endswith("_mm") else "deg", -15.0, 15.0, 0.0, 0.5) for d in _PF),
                 kind="output", acts_on=_PF))
def _pf_frame_offset(table: dict, v: np.ndarray, target: str | None) -> dict:
    for d, dv in zip(_PF, v):
        if d in table:
            table[d] = table[d] + dv
    return table


@register(Effect("time_lag", "Lag of the measured signal behind the model (s)",
                 (Param("lag", "s", -0.2, 0.2, 0.0, 0.01),), kind="output"))
def _lag(table: dict, v: np.ndarray, target: str | None) -> dict:
    t = table["time_s"]
    for k, col in table.items():
        if k != "time_s" and len(col) == len(t):
            table[k] = np.interp(t - v[0], t, col)
    return table


# effects tried only when named: a model with hex menisci runs at a stable step ~100x below the
# rigid model's, so one such candidate can cost more than all the others together
OPT_IN = {"menisci"}


def candidates(model: Model, names: list[str] | None = None, structures: list[str] | None = None) -> list[Effect]:
    """The candidate list for a diagnosis: every registered effect (but the OPT_IN ones,
    unless named), per-structure ones expanded over the model's ligament structures (or the
    ones given)."""
    names = names or [n for n in REGISTRY if n not in OPT_IN]
    unknown = [n for n in names if n not in REGISTRY]
    if unknown:
        raise KneeprepError(f"unknown effect(s) {unknown}; known: {sorted(REGISTRY)}")
    present = sorted({s.structure for s in model.springs})
    structs = structures or present
    out = []
    for n in names:
        e = REGISTRY[n]
        if n in ("reference_strain_offset", "ligament_stiffness_scale", "attachment_shift"):
            out += [e.with_target(s) for s in structs if s in present]
        else:
            out.append(e)
    return out

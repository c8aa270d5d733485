"""The kneeprep Model: plain dataclasses of numpy arrays.

This module is the contract between the assembly stage, the deck writers
(Abaqus ``.inp`` and native ``.kdeck``) and the bundled explicit solver.  It
holds no behaviour beyond light validation helpers.

Units (everywhere inside kneeprep): length mm, force N, time s, mass tonne,
stress MPa, density tonne/mm^3, moment N mm, angle rad (degrees only in
user-facing tables).

Frames: every coordinate in a Model is in the *model frame* (the specimen
frame, mm) at the *reference pose* (the imaged pose).  A rigid body's pose at
time t is the 4x4 transform ``T`` with ``x_current = T[:3,:3] @ x_ref +
T[:3,3]``; at the reference pose every ``T`` is the identity.  Transforms that
brought data into the model frame are recorded in ``Model.frames``.

Naming: bodies, hex bodies, materials, springs, contact pairs, amplitudes,
loads and steps are referred to by name; names are unique within their kind.
Named node/element/surface sets live on the body that owns them.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

UNITS = {"length": "mm", "force": "N", "time": "s", "mass": "tonne",
         "stress": "MPa", "density": "tonne/mm^3", "moment": "N mm", "angle": "rad"}


@dataclass
class TriSurface:
    """Triangulated surface. vertices (n, 3) float mm; faces (m, 3) int, CCW outward."""
    vertices: np.ndarray
    faces: np.ndarray


@dataclass
class RigidBody:
    """A rigid body (bone with rigid cartilage, fixture).

    mass: tonne. com: (3,) mm, model frame at reference pose.
    inertia: (3, 3) tonne mm^2 about the com, axes of the model frame.
    surfaces: named triangulated surfaces in the model frame at reference pose
        (e.g. "bone", "femoral_cartilage").
    anatomical_frame: (4, 4) anatomical coordinate system of the bone in the
        model frame (columns 0..2 = unit axes, column 3 = origin), used by the
        Grood-Suntay post-processing; identity if unknown.
    fixed: the body does not move (ground).
    """
    name: str
    mass: float
    com: np.ndarray
    inertia: np.ndarray
    surfaces: dict[str, TriSurface] = field(default_factory=dict)
    anatomical_frame: np.ndarray = field(default_factory=lambda: np.eye(4))
    fixed: bool = False


@dataclass
class Material:
    """A material law with named parameters (MPa, tonne/mm^3).

    kind:
      "rigid"                 (density only)
      "linear_elastic"        E, nu
      "neo_hookean"           C10, D1
      "orthotropic_fung"      E1, E2, E3, nu12, nu13, nu23, G12, G13, G23, c
                              (small-strain constants; axis 3 = fiber,
                              circumferential for menisci; c = Fung scale
                              [MPa]: W = c/2 (exp(Q) - 1) + volumetric term,
                              Q = E:C0:E / c; bulk modulus implied by C0,
                              see docs/solver-hex.md)
    """
    name: str
    kind: Literal["rigid", "linear_elastic", "neo_hookean", "orthotropic_fung"]
    density: float
    params: dict[str, float] = field(default_factory=dict)


@dataclass
class HexBody:
    """A deformable hexahedral (hex8, Abaqus C3D8 node order) body.

    nodes: (n, 3) float mm.  elements: (m, 8) int, 0-based node indices.
    element_axes: (m, 3, 3) local material axes per element, rows = axes 1, 2, 3
        (axis 3 = fiber / circumferential direction), unit and orthogonal.
    node_sets / element_sets: named index arrays (0-based).
    surfaces: named element-face surfaces, (k, 2) int arrays of
        (element index, face index 0..5 in Abaqus S1..S6 order).
    integration: "reduced" (1 point + hourglass control) or "full" (2x2x2).
    """
    name: str
    nodes: np.ndarray
    elements: np.ndarray
    material: str
    element_axes: np.ndarray
    node_sets: dict[str, np.ndarray] = field(default_factory=dict)
    element_sets: dict[str, np.ndarray] = field(default_factory=dict)
    surfaces: dict[str, np.ndarray] = field(default_factory=dict)
    integration: Literal["reduced", "full"] = "reduced"


@dataclass
class Endpoint:
    """A spring end: a point fixed on a rigid body (``point`` in model frame at
    reference pose, ``node`` = -1) or a node of a hex body (``node`` >= 0,
    ``point`` = that node's reference position)."""
    body: str
    point: np.ndarray
    node: int = -1


@dataclass
class Spring:
    """A two-point spring.

    law "blankevoort": tension-only, F(e) with e = L/L0 - 1:
        F = 0                          e <= 0
        F = k e^2 / (4 e_l)            0 < e <= 2 e_l
        F = k (e - e_l)                e > 2 e_l
      plus damping c_d * k * de/dt while stretching (de/dt > 0, e > 0).
      stiffness = k [N per unit strain]; linear_strain = e_l [-] (the
      *linear-limit* strain; OpenSim's transition_strain is 2 e_l);
      slack_length = L0 [mm]; damping = c_d [s] (OpenSim damping_coefficient).
    law "linear": F = stiffness (L - rest_length), stiffness [N/mm];
      tension_only optional; slack_length holds the rest length [mm].
    structure: the anatomical structure the bundle belongs to ("ACLam", ...).
    estimated: attachments mapped from an atlas rather than digitized.
    """
    name: str
    structure: str
    law: Literal["blankevoort", "linear"]
    a: Endpoint
    b: Endpoint
    stiffness: float
    slack_length: float
    linear_strain: float = 0.03
    damping: float = 0.0
    tension_only: bool = True
    estimated: bool = False


@dataclass
class ContactPair:
    """Penalty contact of a slave surface (or node set) on a rigid master surface.

    master: (body, surface name) of a RigidBody.
    slave: (body, surface name) of a RigidBody, or (hex body, node-set name).
    law: pressure-overclosure law, p in MPa, overclosure h in mm:
      "linear"       p = stiffness * h                 params: stiffness [MPa/mm]
      "exponential"  Abaqus form, params: p0 [MPa] at h = 0, c0 [mm] clearance
                     at which p starts (p = 0 for separation >= c0)
      "tabular"      params: overclosure [mm] and pressure [MPa] arrays
                     (stored in ``table`` (k, 2)), linear interpolation,
                     linear extrapolation beyond the last point
    friction: Coulomb coefficient (regularised in the solver).
    """
    name: str
    master: tuple[str, str]
    slave: tuple[str, str]
    law: Literal["linear", "exponential", "tabular"] = "linear"
    params: dict[str, float] = field(default_factory=dict)
    table: np.ndarray | None = None
    friction: float = 0.0


@dataclass
class Amplitude:
    """Piecewise-linear curve of *total* time [s] -> factor [-]; held constant
    outside the given range."""
    name: str
    time: np.ndarray
    value: np.ndarray


@dataclass
class Load:
    """A load or a kinematic control.

    kind:
      "force"   vector [N] applied at ``point`` (model frame, reference pose,
                moves with the body) of ``body``
      "torque"  vector [N mm] on ``body``
      "prescribed_rotation"  the rotation of ``body`` relative to
                ``relative_to`` about ``axis`` (unit, in ``relative_to``'s
                frame, through ``point``) follows magnitude * amplitude [rad]
      "prescribed_translation"  same for translation along ``axis`` [mm]
      "actuator"  a connector between ``point`` on ``body`` and ``point_b`` on
                ``relative_to`` whose length change (excursion, shortening
                positive) follows magnitude * amplitude [mm]; its force is an
                output (e.g. quadriceps); it only pulls: where the target would
                need a push it goes slack (force 0) instead
    frame: "global" (vector fixed in the model frame) or a body name (vector
        given in reference orientation, rotates with that body).
    vector: (3,) direction times unit magnitude, scaled by magnitude * amplitude.
    steps: names of the steps in which the load is active (empty = all).
    """
    name: str
    kind: Literal["force", "torque", "prescribed_rotation", "prescribed_translation", "actuator"]
    body: str
    vector: np.ndarray = field(default_factory=lambda: np.zeros(3))
    point: np.ndarray = field(default_factory=lambda: np.zeros(3))
    magnitude: float = 1.0
    amplitude: str | None = None
    frame: str = "global"
    relative_to: str | None = None
    axis: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))
    point_b: np.ndarray = field(default_factory=lambda: np.zeros(3))
    steps: list[str] = field(default_factory=list)


@dataclass
class Step:
    """An analysis step run after the previous one (explicit dynamics).

    duration [s]; damping: mass-proportional damping [1/s] for quasi-static
    phases; output_interval [s]; target_dt: mass scaling target step [s]
    (0 = no mass scaling).
    """
    name: str
    duration: float
    damping: float = 0.0
    output_interval: float = 0.01
    target_dt: float = 0.0


@dataclass
class Model:
    """A complete knee model for one specimen, condition and load case."""
    name: str
    bodies: list[RigidBody] = field(default_factory=list)
    hex_bodies: list[HexBody] = field(default_factory=list)
    materials: list[Material] = field(default_factory=list)
    springs: list[Spring] = field(default_factory=list)
    contacts: list[ContactPair] = field(default_factory=list)
    amplitudes: list[Amplitude] = field(default_factory=list)
    loads: list[Load] = field(default_factory=list)
    steps: list[Step] = field(default_factory=list)
    gravity: np.ndarray = field(default_factory=lambda: np.zeros(3))
    frames: dict[str, np.ndarray] = field(default_factory=dict)
    meta: dict[str, str] = field(default_factory=dict)

    # -- lookup helpers -------------------------------------------------
    def body(self, name: str) -> RigidBody:
        for b in self.bodies:
            if b.name == name:
                return b
        raise KeyError(f"model {self.name!r}: no rigid body named {name!r}")

    def hex_body(self, name: str) -> HexBody:
        for h in self.hex_bodies:
            if h.name == name:
                return h
        raise KeyError(f"model {self.name!r}: no hex body named {name!r}")

    def material(self, name: str) -> Material:
        for m in self.materials:
            if m.name == name:
                return m
        raise KeyError(f"model {self.name!r}: no material named {name!r}")

    def amplitude(self, name: str) -> Amplitude:
        for a in self.amplitudes:
            if a.name == name:
                return a
        raise KeyError(f"model {self.name!r}: no amplitude named {name!r}")

    def total_time(self) -> float:
        return float(sum(s.duration for s in self.steps))

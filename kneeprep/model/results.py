"""Solver results: the contract between the solver (writer) and post (reader).

All arrays are per output frame (first axis n_frames).  Units as in
kneeprep.model.model (mm, N, s, N mm).  Stored as HDF5 ``results.h5``
(see docs/results-format.md); the solver owns read/write
(kneeprep.solver.results_io).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Results:
    """time: (n,) s.  step: (n,) int index into step_names.
    body_names: rigid bodies; body_poses: (n, nb, 4, 4) reference -> current.
    spring_names/spring_structures: per spring; spring_forces: (n, ns) N
    (tension positive); spring_lengths: (n, ns) mm.
    contact_names; contact_force: (n, nc, 3) N total force on the slave in the
    model frame; contact_area: (n, nc) mm^2; contact_cop: (n, nc, 3) mm
    centre of pressure in the model frame (NaN when no contact).
    load_names; load_values: (n, nl) applied magnitude at each frame (N, N mm,
    rad or mm per the load kind); actuator_forces: (n, nl) N (NaN for
    non-actuator loads).
    hex_positions: hex body name -> (n, nn, 3) mm.
    energy: name -> (n,) N mm; keys kinetic, internal, external_work,
    contact, damping, mass_scaling_added_mass (tonne, constant).
    complete: False if the run stopped early; message says why.
    """
    time: np.ndarray
    step: np.ndarray
    step_names: list[str]
    body_names: list[str]
    body_poses: np.ndarray
    spring_names: list[str] = field(default_factory=list)
    spring_structures: list[str] = field(default_factory=list)
    spring_forces: np.ndarray | None = None
    spring_lengths: np.ndarray | None = None
    contact_names: list[str] = field(default_factory=list)
    contact_force: np.ndarray | None = None
    contact_area: np.ndarray | None = None
    contact_cop: np.ndarray | None = None
    load_names: list[str] = field(default_factory=list)
    load_values: np.ndarray | None = None
    actuator_forces: np.ndarray | None = None
    hex_positions: dict[str, np.ndarray] = field(default_factory=dict)
    energy: dict[str, np.ndarray] = field(default_factory=dict)
    complete: bool = True
    message: str = ""
    meta: dict[str, str] = field(default_factory=dict)

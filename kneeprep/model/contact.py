"""Contact pairs, pressure-overclosure laws and rigid-body mass properties.

Cartilage is rigid for contact (the study: penalty contact with a calibrated
pressure-overclosure law, friction 0.01); a meniscus is a deformable slave node set against a
rigid cartilage master (frictionless).  The default linear slope comes from the elastic
foundation of a cartilage layer of combined thickness t (Blankevoort et al. 1991, J Biomech
24:1019 use this foundation model for knee cartilage contact)::

    p = E (1 - nu) / ((1 + nu)(1 - 2 nu)) * h / t        [MPa], h overclosure [mm]
"""
from __future__ import annotations

import numpy as np

from ..errors import KneeprepError
from .model import ContactPair, RigidBody, TriSurface

#: Default cartilage pairs: name -> (master body, master surface, slave body, slave surface)
CARTILAGE_PAIRS = {
    "tf_medial": ("femur", "femoral_cartilage", "tibia", "medial_tibial_cartilage"),
    "tf_lateral": ("femur", "femoral_cartilage", "tibia", "lateral_tibial_cartilage"),
    "pf": ("femur", "femoral_cartilage", "patella", "patellar_cartilage"),
}


def elastic_foundation_stiffness(E: float, nu: float, thickness: float) -> float:
    """Linear pressure-overclosure slope [MPa/mm] of an elastic foundation layer.

    E [MPa], nu [-] (< 0.5), thickness [mm] (combined, both layers)."""
    if not (E > 0 and 0 <= nu < 0.5 and thickness > 0):
        raise KneeprepError(f"elastic foundation: need E > 0, 0 <= nu < 0.5, thickness > 0 (got {E}, {nu}, {thickness})")
    return E * (1.0 - nu) / ((1.0 + nu) * (1.0 - 2.0 * nu)) / thickness


def law_from_params(p) -> tuple[str, dict, np.ndarray | None, float]:
    """(law, params, table, friction) from a :class:`kneeprep.model.params.ContactLawParams`."""
    if p.law == "linear":
        k = p.stiffness if p.stiffness is not None else elastic_foundation_stiffness(p.E, p.nu, p.thickness)
        return "linear", {"stiffness": float(k)}, None, float(p.friction)
    if p.law == "exponential":
        return "exponential", {"p0": float(p.p0), "c0": float(p.c0)}, None, float(p.friction)
    h, pr = np.asarray(p.overclosure, float), np.asarray(p.pressure, float)
    if len(h) < 2 or h.shape != pr.shape or np.any(np.diff(h) <= 0) or h[0] != 0 or pr[0] != 0:
        raise KneeprepError("contact tabular law: overclosure and pressure need >= 2 equal-length values, "
                            "overclosure strictly increasing from 0 and pressure 0 at 0")
    return "tabular", {}, np.column_stack([h, pr]), float(p.friction)


def pressure(pair: ContactPair, overclosure) -> np.ndarray:
    """Contact pressure [MPa] of a pair's law at overclosure h [mm] (h < 0 = gap).

    linear: p = k h (h > 0); exponential (Abaqus form): p = p0/(e-1) (h/c0 + 1)(exp(h/c0 + 1) - 1)
    for h > -c0, else 0; tabular: linear interpolation, linear extrapolation past the last point.
    """
    h = np.asarray(overclosure, float)
    if pair.law == "linear":
        return np.where(h > 0, pair.params["stiffness"] * h, 0.0)
    if pair.law == "exponential":
        p0, c0 = pair.params["p0"], pair.params["c0"]
        x = h / c0 + 1.0
        return np.where(h > -c0, p0 / (np.e - 1.0) * x * (np.exp(x) - 1.0), 0.0)
    t = np.asarray(pair.table, float)
    slope = (t[-1, 1] - t[-2, 1]) / (t[-1, 0] - t[-2, 0])
    p = np.interp(h, t[:, 0], t[:, 1])
    p = np.where(h > t[-1, 0], t[-1, 1] + slope * (h - t[-1, 0]), p)
    return np.where(h > 0, p, 0.0)


def cartilage_pairs(bodies: list[RigidBody], params) -> list[ContactPair]:
    """Cartilage-cartilage pairs (``params.pairs`` of :data:`CARTILAGE_PAIRS`) whose surfaces exist.

    Raises KneeprepError for an unknown pair name; pairs whose surfaces are missing are skipped
    (a model without a patella has no PF pair)."""
    have = {(b.name, s) for b in bodies for s in b.surfaces}
    law, lp, table, mu = law_from_params(params.cartilage)
    out = []
    for name in params.pairs:
        if name not in CARTILAGE_PAIRS:
            raise KneeprepError(f"contact.pairs: unknown pair {name!r}; known: {', '.join(CARTILAGE_PAIRS)}")
        mb, ms, sb, ss = CARTILAGE_PAIRS[name]
        if (mb, ms) in have and (sb, ss) in have:
            out.append(ContactPair(name, (mb, ms), (sb, ss), law, dict(lp), None if table is None else table.copy(), mu))
    return out


def meniscus_pairs(meniscus: str, side: str, params) -> list[ContactPair]:
    """Meniscus-cartilage pairs: superior face on the femoral cartilage, inferior face on the
    tibial cartilage of its compartment (slave = hex node sets set_superior / set_inferior)."""
    law, lp, table, mu = law_from_params(params.meniscus)
    tib = f"{side}_tibial_cartilage"
    def tab():
        return None if table is None else table.copy()
    return [
        ContactPair(f"{meniscus}_femoral", ("femur", "femoral_cartilage"), (meniscus, "set_superior"), law, dict(lp),
                    tab(), mu),
        ContactPair(f"{meniscus}_tibial", ("tibia", tib), (meniscus, "set_inferior"), law, dict(lp), tab(), mu),
    ]


def mass_properties(surfaces: list[TriSurface], density: float) -> dict:
    """Mass [tonne], centre of mass (3,) [mm] and inertia (3, 3) [tonne mm^2] about the com.

    The volume is the union of the closed surfaces; a surface that is not watertight is replaced
    by its convex hull (recorded in ``approximations``).  density [tonne/mm^3]."""
    import trimesh
    vols, approx = [], []
    for i, s in enumerate(surfaces):
        m = trimesh.Trimesh(np.asarray(s.vertices, float), np.asarray(s.faces), process=True)
        if not m.is_watertight or m.volume <= 0:
            m = m.convex_hull
            approx.append(i)
        vols.append(m)
    if not vols:
        raise KneeprepError("mass_properties: no surfaces")
    mass = 0.0
    first = np.zeros(3)
    second = np.zeros((3, 3))
    for m in vols:
        m.density = 1.0
        mp = m.mass_properties
        V, c, I = float(mp["mass"]), np.asarray(mp["center_mass"]), np.asarray(mp["inertia"])
        mass += V
        first += V * c
        # parallel axis: shift inertia about its own com to the origin, summed, shifted back later
        second += I + V * (np.dot(c, c) * np.eye(3) - np.outer(c, c))
    com = first / mass
    I0 = second - mass * (np.dot(com, com) * np.eye(3) - np.outer(com, com))
    return {"mass": mass * density, "com": com, "inertia": I0 * density, "volume": mass,
            "approximations": approx}

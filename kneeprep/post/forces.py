"""Ligament, contact, quadriceps and applied-load outputs in anatomical frames.

All functions take the Model (for spring ends, contact pairs, loads) and the
solver Results, and return dicts of (n,) arrays keyed by the column names of
the results tables (units in the suffix: _N, _Nm, _mm).  Vectors are
expressed in the tibial (or patellar) anatomical frame with the signs of the
kinematics columns: anterior, superior, lateral (the lateral component is
mirrored for left knees).

Sign conventions
----------------
* Ligament forces on the tibia: a bundle pulls its tibial end towards its
  other end; the vector sum over the tibiofemoral bundles is split into the
  *tensile* part (component along the tibial long axis, +y, i.e. pulling the
  tibia proximally onto the femur, positive) and the *shear* part (magnitude
  of the component in the tibial transverse plane).
* Contact: the force the femur exerts on the tibia (directly, or through a
  meniscus) for the TF compartments, and the force the femur exerts on the
  patella for PF; magnitudes in *_contact_N; the centre of pressure (force-
  weighted over the pairs of a compartment) in the tibial frame
  (tf_*_cop_anterior_mm, tf_*_cop_lateral_mm) or the patellar frame
  (pf_cop_lateral_mm, pf_cop_superior_mm).  NaN where there is no contact.
* Applied loads: forces/torques on the tibia (or fibula) as they are;
  forces/torques on the femur negated (the equivalent load on the tibia for
  the relative motion).  Forces in the tibial frame (applied_anterior_N,
  applied_lateral_N, applied_superior_N); torques about the Grood-Suntay
  axes with the kinematic signs: applied_flexion_Nm about the femoral
  medial-lateral axis, applied_valgus_Nm about the floating axis,
  applied_external_Nm about the tibial long axis (N m = N mm / 1000).
  Loads on other bodies (e.g. the patella) are not reported here.  A load
  restricted to some steps (``Load.steps``) counts as zero in the other steps.
"""
from __future__ import annotations

import re

import numpy as np

from kneeprep.errors import KneeprepError
from kneeprep.model.model import Model
from kneeprep.model.results import Results


def column_name(structure: str) -> str:
    """Column-safe name for a structure: runs of characters other than [A-Za-z0-9] become '_'."""
    s = re.sub(r"[^A-Za-z0-9]+", "_", str(structure)).strip("_")
    if not s:
        raise KneeprepError(f"structure name {structure!r} has no usable characters for a column name")
    return s


def _body_index(results: Results, name: str) -> int:
    try:
        return results.body_names.index(name)
    except ValueError:
        raise KneeprepError(f"results have no body {name!r} (bodies: {results.body_names})") from None


def endpoint_positions(model: Model, results: Results, endpoint) -> np.ndarray:
    """Current position (n, 3) mm of a spring Endpoint at each output frame."""
    if endpoint.node >= 0:
        if endpoint.body not in results.hex_positions:
            raise KneeprepError(f"spring end on hex body {endpoint.body!r} node {endpoint.node}: no hex_positions "
                                f"for that body in the results")
        return np.asarray(results.hex_positions[endpoint.body][:, endpoint.node, :], float)
    P = results.body_poses[:, _body_index(results, endpoint.body)]
    return np.einsum("nij,j->ni", P[:, :3, :3], np.asarray(endpoint.point, float)) + P[:, :3, 3]


def spring_structures(model: Model, results: Results) -> list[str]:
    """Structure of each spring in results order (Results.spring_structures, else the Model's)."""
    if results.spring_structures and len(results.spring_structures) == len(results.spring_names):
        return list(results.spring_structures)
    by_name = {s.name: s.structure for s in model.springs}
    missing = [n for n in results.spring_names if n not in by_name]
    if missing:
        raise KneeprepError(f"springs {missing[:5]} in the results are not in the model")
    return [by_name[n] for n in results.spring_names]


def ligament_forces(model: Model, results: Results) -> dict[str, np.ndarray]:
    """Force of each structure (sum of its bundles' tensions) per frame.

    Returns
    -------
    dict column name ``<structure>_N`` -> (n,) N, in order of first appearance.
    """
    n = len(results.time)
    if not results.spring_names:
        return {}
    if results.spring_forces is None or np.shape(results.spring_forces) != (n, len(results.spring_names)):
        raise KneeprepError(f"results.spring_forces must have shape ({n}, {len(results.spring_names)}), got "
                            f"{None if results.spring_forces is None else np.shape(results.spring_forces)}")
    out: dict[str, np.ndarray] = {}
    for j, s in enumerate(spring_structures(model, results)):
        key = column_name(s) + "_N"
        out[key] = out.get(key, np.zeros(n)) + results.spring_forces[:, j]
    return out


def _to_local(T: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Components (n, 3) of global vectors v (n, 3) in frames T (n, 4, 4)."""
    return np.einsum("nji,nj->ni", T[:, :3, :3], v)


def _point_local(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    return _to_local(T, p - T[:, :3, 3])


def _lat(side: str) -> float:
    return -1.0 if side == "left" else 1.0


def total_ligament_force(model: Model, results: Results, T_tib: np.ndarray, side: str, femur: str = "femur",
                         tibia_bodies: tuple[str, ...] = ("tibia", "fibula")) -> dict[str, np.ndarray]:
    """Vector sum of the tibiofemoral ligament forces on the tibia, in the tibial frame.

    A bundle counts when one end is on ``femur`` and the other on one of
    ``tibia_bodies``; linear springs (meniscal horns) never count.

    Parameters
    ----------
    T_tib : (n, 4, 4) tibial anatomical frames in the global frame.
    side : "right" or "left"

    Returns
    -------
    dict of (n,) N: lig_total_N (magnitude), lig_tensile_N (along +y_tib),
    lig_shear_N (transverse magnitude), lig_anterior_N, lig_lateral_N.
    """
    n = len(results.time)
    springs = {s.name: s for s in model.springs}
    F = np.zeros((n, 3))
    for j, name in enumerate(results.spring_names):
        s = springs.get(name)
        if s is None or s.law != "blankevoort":
            continue
        ends = {s.a.body: s.a, s.b.body: s.b}
        if femur not in ends or not any(b in ends and b != femur for b in tibia_bodies):
            continue
        tib_end = s.a if s.a.body in tibia_bodies else s.b
        other = s.b if tib_end is s.a else s.a
        pt, po = endpoint_positions(model, results, tib_end), endpoint_positions(model, results, other)
        d = po - pt
        L = np.linalg.norm(d, axis=1, keepdims=True)
        with np.errstate(invalid="ignore", divide="ignore"):
            u = np.where(L > 0, d / L, 0.0)
        F += results.spring_forces[:, j, None] * u
    loc = _to_local(T_tib, F)
    return {"lig_total_N": np.linalg.norm(F, axis=1), "lig_tensile_N": loc[:, 1],
            "lig_shear_N": np.hypot(loc[:, 0], loc[:, 2]), "lig_anterior_N": loc[:, 0],
            "lig_lateral_N": _lat(side) * loc[:, 2]}


def _compartment(pair) -> str | None:
    text = " ".join([pair.name, *pair.master, *pair.slave]).lower()
    med, lat = "medial" in text, "lateral" in text
    if med and not lat:
        return "medial"
    if lat and not med:
        return "lateral"
    return None


def contact_summary(model: Model, results: Results, T_tib: np.ndarray, side: str, T_pat: np.ndarray | None = None,
                    femur: str = "femur", tibia_bodies: tuple[str, ...] = ("tibia", "fibula"),
                    patella: str = "patella") -> dict[str, np.ndarray]:
    """TF medial/lateral and PF contact force and centre of pressure.

    TF pairs: femur against a tibia body or a meniscus (any hex body whose name
    contains "menisc").  The compartment comes from the words "medial" /
    "lateral" in the pair or surface names; a pair naming neither is split
    per frame by the side of its centre of pressure relative to the tibial
    origin (lateral coordinate >= 0 -> lateral).

    Returns
    -------
    dict of (n,) arrays: tf_medial_contact_N, tf_lateral_contact_N,
    tf_contact_N, tf_{medial,lateral}_cop_anterior_mm,
    tf_{medial,lateral}_cop_lateral_mm, tf_{medial,lateral}_contact_superior_N
    (compressive component along -y_tib, positive when pushing the tibia
    distally), and, when ``T_pat`` is given and a PF pair exists,
    pf_contact_N, pf_cop_lateral_mm, pf_cop_superior_mm.  Empty if the
    results carry no contact.
    """
    n = len(results.time)
    if not results.contact_names or results.contact_force is None:
        return {}
    pairs = {c.name: c for c in model.contacts}
    menisci = {h.name for h in model.hex_bodies if "menisc" in h.name.lower()}
    lat = _lat(side)
    acc = {k: (np.zeros((n, 3)), np.zeros((n, 3)), np.zeros(n)) for k in ("medial", "lateral", "pf")}
    have_pf = False
    for j, cname in enumerate(results.contact_names):
        c = pairs.get(cname)
        if c is None:
            raise KneeprepError(f"contact {cname!r} in the results is not in the model")
        mb, sb = c.master[0], c.slave[0]
        other = sb if mb == femur else mb if sb == femur else None
        if other is None:
            continue
        f = np.asarray(results.contact_force[:, j], float)
        f = f if sb == other else -f                    # force of the femur on the other body
        cop = np.asarray(results.contact_cop[:, j], float) if results.contact_cop is not None else np.full((n, 3), np.nan)
        mag = np.linalg.norm(f, axis=1)
        ok = np.isfinite(cop).all(axis=1) & (mag > 0)
        w = np.where(ok, mag, 0.0)
        copz = np.where(ok[:, None], cop, 0.0)
        if other == patella:
            if T_pat is None:
                continue
            have_pf = True
            F_, C_, W_ = acc["pf"]
            acc["pf"] = (F_ + np.nan_to_num(f), C_ + w[:, None] * copz, W_ + w)
            continue
        if other not in tibia_bodies and other not in menisci:
            continue
        comp = _compartment(c)
        if comp is None:
            side_lat = lat * _point_local(T_tib, np.where(ok[:, None], cop, T_tib[:, :3, 3]))[:, 2] >= 0
            masks = {"lateral": side_lat, "medial": ~side_lat}
        else:
            masks = {comp: np.ones(n, bool), ("lateral" if comp == "medial" else "medial"): np.zeros(n, bool)}
        for k, m in masks.items():
            F_, C_, W_ = acc[k]
            acc[k] = (F_ + np.where(m[:, None], np.nan_to_num(f), 0.0), C_ + (w * m)[:, None] * copz, W_ + w * m)
    out: dict[str, np.ndarray] = {}
    for k in ("medial", "lateral"):
        F_, C_, W_ = acc[k]
        with np.errstate(invalid="ignore", divide="ignore"):
            cop = np.where(W_[:, None] > 0, C_ / W_[:, None], np.nan)
        loc = _point_local(T_tib, cop)
        out[f"tf_{k}_contact_N"] = np.linalg.norm(F_, axis=1)
        out[f"tf_{k}_contact_superior_N"] = -_to_local(T_tib, F_)[:, 1]
        out[f"tf_{k}_cop_anterior_mm"] = loc[:, 0]
        out[f"tf_{k}_cop_lateral_mm"] = lat * loc[:, 2]
    out["tf_contact_N"] = np.linalg.norm(acc["medial"][0] + acc["lateral"][0], axis=1)
    if have_pf:
        F_, C_, W_ = acc["pf"]
        with np.errstate(invalid="ignore", divide="ignore"):
            cop = np.where(W_[:, None] > 0, C_ / W_[:, None], np.nan)
        loc = _point_local(T_pat, cop)
        out["pf_contact_N"] = np.linalg.norm(F_, axis=1)
        out["pf_cop_lateral_mm"] = lat * loc[:, 2]
        out["pf_cop_superior_mm"] = loc[:, 1]
    return out


def quadriceps_force(model: Model, results: Results) -> np.ndarray | None:
    """Sum of the actuator forces (n,) N of actuator loads whose name contains "quad"; None if none."""
    if results.actuator_forces is None:
        return None
    kinds = {ld.name: ld.kind for ld in model.loads}
    idx = [j for j, nm in enumerate(results.load_names) if "quad" in nm.lower() and kinds.get(nm, "actuator") == "actuator"]
    if not idx:
        return None
    return np.nansum(np.asarray(results.actuator_forces, float)[:, idx], axis=1)


def applied_loads(model: Model, results: Results, T_fem: np.ndarray, T_tib: np.ndarray, side: str,
                  femur: str = "femur", tibia_bodies: tuple[str, ...] = ("tibia", "fibula")) -> dict[str, np.ndarray]:
    """Applied forces and torques in the kinematics frame and sign convention (module docstring).

    Returns
    -------
    dict of (n,) arrays; only the columns of load kinds present:
    applied_anterior_N, applied_lateral_N, applied_superior_N,
    applied_flexion_Nm, applied_valgus_Nm, applied_external_Nm.
    """
    n = len(results.time)
    if results.load_values is None or not results.load_names:
        return {}
    loads = {ld.name: ld for ld in model.loads}
    lat = _lat(side)
    mirror = -1.0 if side == "right" else 1.0
    Fsum, Msum = np.zeros((n, 3)), np.zeros((n, 3))
    has_f = has_m = False
    for j, nm in enumerate(results.load_names):
        ld = loads.get(nm)
        if ld is None or ld.kind not in ("force", "torque"):
            continue
        if ld.body in tibia_bodies:
            sgn = 1.0
        elif ld.body == femur:
            sgn = -1.0
        else:
            continue
        v = np.asarray(ld.vector, float)
        if ld.frame == "global":
            vg = np.broadcast_to(v, (n, 3))
        else:
            P = results.body_poses[:, _body_index(results, ld.frame)]
            vg = np.einsum("nij,j->ni", P[:, :3, :3], v)
        val = np.asarray(results.load_values[:, j], float).copy()
        if ld.steps:                  # the solver reports the amplitude value also while a load is inactive
            names = np.asarray(results.step_names, dtype=object)[np.asarray(results.step, int)]
            val[~np.isin(names, list(ld.steps))] = 0.0
        vec = sgn * vg * val[:, None]
        if ld.kind == "force":
            Fsum += vec
            has_f = True
        else:
            Msum += vec
            has_m = True
    out: dict[str, np.ndarray] = {}
    if has_f:
        loc = _to_local(T_tib, Fsum)
        out.update(applied_anterior_N=loc[:, 0], applied_lateral_N=lat * loc[:, 2], applied_superior_N=loc[:, 1])
    if has_m:
        e1 = T_fem[:, :3, 2]
        e3 = T_tib[:, :3, 1]
        e2 = np.cross(e3, e1)
        e2 /= np.linalg.norm(e2, axis=1, keepdims=True)
        dot = lambda u, w: np.einsum("ni,ni->n", u, w)  # noqa: E731
        out.update(applied_flexion_Nm=-dot(Msum, e1) / 1000.0, applied_valgus_Nm=mirror * dot(Msum, e2) / 1000.0,
                   applied_external_Nm=mirror * dot(Msum, e3) / 1000.0)
    return out

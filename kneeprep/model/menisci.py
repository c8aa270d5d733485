"""Menisci: deformable hex bodies with an orthotropic Fung material, horn springs and periphery
springs to the tibia, and meniscus-cartilage contact.

Horn attachment (REFERENCE.md, after the study): each horn is tied to the tibia by N linear
springs, ``k = E A / (N L)`` with E = 600 MPa, A ~ 30 mm^2, N = 37 and L the horn length taken
from the geometry.  The horn's tibial insertion lies beyond the end of the meniscal arc: without
digitized insertions (landmarks ``<meniscus>_<horn>_tibia``) the insertion is the horn end-cap
centroid continued along the fibre direction by ``horn_extension`` and snapped to the tibial bone.
Periphery springs (medial 16, lateral 8) join outer-rim nodes to the closest tibial-bone points.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import KneeprepError
from .model import Endpoint, HexBody, Material, Model, Spring

HORNS = ("anterior", "posterior")


def fung_material(name: str, p) -> Material:
    """Material "orthotropic_fung" from :class:`~kneeprep.model.params.FungMaterialParams`."""
    keys = ("E1", "E2", "E3", "nu12", "nu13", "nu23", "G12", "G13", "G23", "c")
    return Material(name, "orthotropic_fung", float(p.density), {k: float(getattr(p, k)) for k in keys})


def horn_stiffness(E: float, A: float, N: int, L: float) -> float:
    """k = E A / (N L) [N/mm] of one of N parallel horn springs (E MPa, A mm^2, L mm)."""
    if min(E, A, L) <= 0 or N < 1:
        raise KneeprepError(f"horn stiffness: need E, A, L > 0 and N >= 1 (got E={E}, A={A}, N={N}, L={L})")
    return E * A / (N * L)


def read_hex_body(vtu_path: str | Path, name: str, material: str) -> HexBody:
    """HexBody from the mesh stage's .vtu (kneeprep.geometry.mesh_stage.read_hex_body)."""
    from ..geometry.mesh_stage import read_hex_body as _read
    if not Path(vtu_path).exists():
        raise KneeprepError(f"{vtu_path}: hex mesh of {name} not found (run the mesh stage)")
    return _read(vtu_path, name, material)


def node_set(h: HexBody, name: str) -> tuple[str, np.ndarray]:
    """(key, indices) of node set ``name`` or ``set_<name>`` of a hex body."""
    for k in (name, f"set_{name}"):
        if k in h.node_sets:
            return k, np.asarray(h.node_sets[k], dtype=np.int64)
    raise KneeprepError(f"hex body {h.name}: no node set {name!r} (has {', '.join(sorted(h.node_sets))})")


def spread(points: np.ndarray, n: int) -> np.ndarray:
    """Indices of ``n`` points spread over ``points`` (farthest-point sampling, deterministic)."""
    P = np.asarray(points, float)
    if n >= len(P):
        return np.arange(len(P))
    idx = [int(np.argmin(((P - P.mean(0)) ** 2).sum(1)))]
    d = ((P - P[idx[0]]) ** 2).sum(1)
    for _ in range(n - 1):
        j = int(np.argmax(d))
        idx.append(j)
        d = np.minimum(d, ((P - P[j]) ** 2).sum(1))
    return np.sort(np.array(idx))


def _horn_nodes(h: HexBody, horn: str, n: int) -> np.ndarray:
    """Nodes of the horn: its end cap if that has >= n nodes, else the whole horn node set."""
    for nm in (f"{horn}_horn_end", f"{horn}_horn"):
        try:
            nodes = node_set(h, nm)[1]
        except KneeprepError:
            continue
        if len(nodes) >= n or nm == f"{horn}_horn":
            return nodes
    raise KneeprepError(f"hex body {h.name}: no node set {horn}_horn_end or {horn}_horn")


def _fiber_direction_at(h: HexBody, nodes: np.ndarray) -> np.ndarray:
    """Mean fibre (axis 3) direction of the elements touching ``nodes``."""
    mask = np.isin(h.elements, nodes).any(axis=1)
    a = h.element_axes[mask, 2].mean(axis=0)
    return a / np.linalg.norm(a)


def horn_springs(h: HexBody, tibia_bone, p, horn: str, insertion=None, horn_extension: float = 12.0):
    """The N horn springs of one horn.

    Parameters
    ----------
    h : meniscus HexBody; tibia_bone : TriSurface of the tibia (model frame).
    p : MenisciParams.  horn : "anterior" or "posterior".
    insertion : (3,) digitized tibial insertion [mm] or None (see module doc).
    horn_extension : mm beyond the end cap along the fibre direction (outward) before snapping.

    Returns
    -------
    springs, info dict (L mean/min/max, k, N, insertion point).
    """
    from .landmarks import closest_points
    nodes = _horn_nodes(h, horn, p.horn_springs)
    pick = nodes[spread(h.nodes[nodes], p.horn_springs)]
    if len(pick) < p.horn_springs:
        raise KneeprepError(f"{h.name} {horn} horn: node set has {len(pick)} nodes, fewer than "
                            f"horn_springs = {p.horn_springs}")
    X = h.nodes[pick]
    if insertion is None:
        c = X.mean(axis=0)
        f = _fiber_direction_at(h, pick)
        # fibre axis runs anterior -> posterior: outward is -f at the anterior horn, +f at the posterior
        out = -f if horn == "anterior" else f
        if np.dot(out, c - h.nodes.mean(axis=0)) < 0:
            out = -out
        target = c + horn_extension * out
        insertion = closest_points(tibia_bone, target[None, :])[0][0]
        source = "estimated (end cap + extension, snapped to tibia)"
    else:
        insertion = np.asarray(insertion, float)
        source = "landmark"
    # each spring: node -> insertion point shifted by the node's offset from the horn centroid,
    # so the springs are parallel (a distributed insertion of the horn's cross-section)
    ends = insertion[None, :] + (X - X.mean(axis=0)) * 0.5
    ends = closest_points(tibia_bone, ends)[0]
    L = np.linalg.norm(ends - X, axis=1)
    if np.any(L < 0.5):
        raise KneeprepError(f"{h.name} {horn} horn: a horn spring is shorter than 0.5 mm (insertion on the horn?)")
    Lh = float(L.mean())
    k = horn_stiffness(p.horn_modulus, p.horn_area, p.horn_springs, Lh)
    springs = [Spring(f"{h.name}_{horn}_horn_{i + 1}", f"{h.name}_{horn}_horn", "linear",
                      Endpoint(h.name, h.nodes[n].copy(), int(n)), Endpoint("tibia", ends[i].copy()),
                      stiffness=k, slack_length=float(L[i]), tension_only=False,
                      estimated=source != "landmark")
               for i, n in enumerate(pick)]
    return springs, {"N": int(len(pick)), "L_mean_mm": Lh, "L_min_mm": float(L.min()), "L_max_mm": float(L.max()),
                     "k_N_per_mm": k, "insertion": insertion, "source": source}


def periphery_springs(h: HexBody, tibia_bone, p, n: int):
    """``n`` linear springs from outer-rim nodes (node set ``periphery``) to the tibial-bone
    points closest to the node moved ``p.periphery_drop`` mm inferiorly (meniscal axis 2 is
    superior): the coronary attachment on the tibial rim below the meniscus; k per spring = ``p.periphery_stiffness`` or E A / (n L)."""
    from .landmarks import closest_points
    if n == 0:
        return [], {"N": 0}
    _, rim = node_set(h, "periphery")
    pick = rim[spread(h.nodes[rim], n)]
    X = h.nodes[pick]
    sup = h.element_axes[:, 1].mean(axis=0)
    sup /= np.linalg.norm(sup)
    ends = closest_points(tibia_bone, X - p.periphery_drop * sup[None, :])[0]
    L = np.linalg.norm(ends - X, axis=1)
    if np.any(L < 0.5):
        raise KneeprepError(f"{h.name}: a periphery node lies on the tibial bone (spring length < 0.5 mm)")
    k = p.periphery_stiffness if p.periphery_stiffness is not None else horn_stiffness(
        p.horn_modulus, p.horn_area, n, float(L.mean()))
    springs = [Spring(f"{h.name}_periphery_{i + 1}", f"{h.name}_periphery", "linear",
                      Endpoint(h.name, X[i].copy(), int(nd)), Endpoint("tibia", ends[i].copy()),
                      stiffness=float(k), slack_length=float(L[i]), tension_only=False, estimated=True)
               for i, nd in enumerate(pick)]
    return springs, {"N": int(len(pick)), "L_mean_mm": float(L.mean()), "k_N_per_mm": float(k)}


def add_menisci(model: Model, p, hex_meshes: dict, contact_params, landmarks=None) -> dict:
    """Add both menisci (hex bodies from ``hex_meshes`` name -> .vtu or HexBody), their material,
    horn and periphery springs and contact pairs to ``model`` in place; returns a report."""
    from .contact import meniscus_pairs
    mat = fung_material("meniscus_fung", p.material)
    if not any(m.name == mat.name for m in model.materials):
        model.materials.append(mat)
    tib = model.body("tibia").surfaces["bone"]
    report = {}
    for name in ("medial_meniscus", "lateral_meniscus"):
        if name not in hex_meshes:
            raise KneeprepError(f"menisci.enabled but no hex mesh for {name} (run the mesh stage or set "
                                f"menisci.enabled: false)")
        src = hex_meshes[name]
        h = src if isinstance(src, HexBody) else read_hex_body(src, name, mat.name)
        h.material = mat.name
        h.integration = p.integration
        model.hex_bodies.append(h)
        side = name.split("_")[0]
        rep = {}
        for horn in HORNS:
            ins = None
            if landmarks is not None and f"{name}_{horn}_horn_tibia" in landmarks:
                ins = landmarks.get(f"{name}_{horn}_horn_tibia")
            s, info = horn_springs(h, tib, p, horn, insertion=ins, horn_extension=p.horn_extension)
            model.springs.extend(s)
            rep[f"{horn}_horn"] = info
        n_p = p.periphery_springs_medial if side == "medial" else p.periphery_springs_lateral
        s, info = periphery_springs(h, tib, p, n_p)
        model.springs.extend(s)
        rep["periphery"] = info
        pairs = meniscus_pairs(name, side, contact_params)
        for c in pairs:
            key, _ = node_set(h, c.slave[1].removeprefix("set_"))
            c.slave = (name, key)
        model.contacts.extend(pairs)
        report[name] = rep
    return report

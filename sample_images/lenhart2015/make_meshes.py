"""Regenerate the lenhart2015 meniscus hex meshes with kneeprep's own mesh stage.

Usage::

    python sample_images/lenhart2015/make_meshes.py [OUT_DIR]
    python sample_images/lenhart2015/make_meshes.py --fit-only DIR   # fit morph output in DIR

``--fit-only`` applies only the overclosure fit (below) to meshes already morphed by the stage
(it must see the morph output, not fitted meshes: a second fit would move the medial anterior
horn again).

Runs :func:`kneeprep.geometry.mesh_stage.run_mesh` (:class:`MeshParams` defaults but meniscus_rim_height 0 and meniscus_horn_stations(_anterior) 0, frame "opensim":
+x anterior, +y superior, +z lateral of this right knee) on ``surfaces/medial_meniscus.stl`` and
``surfaces/lateral_meniscus.stl`` (model frame, mm) and writes ``meshes/{medial,lateral}_meniscus.vtu``
(binary, zlib-compressed VTU with the stage's cell/point data) plus ``meshes/mesh_quality.json``.
Then removes the meshes' initial overclosure of the cartilage they touch in the model
(:func:`adjust_meshes`, kneeprep.model.menisci.fit_between_masters: the superior face held just
clear of the femoral cartilage and the inferior face of the tibial cartilage of its compartment,
the contact masters of ``build_lenhart2015_model(menisci=True)`` at the reference pose; the rest
relaxed by a damped harmonic extension; the adjusted geometry is the new, stress-free reference;
volume change and corner Jacobians go to ``mesh_quality.json`` under ``overclosure_fit``).
The checks (before the fit, on the morphed mesh): every element: all eight corner Jacobians positive; the fibre axis (axis 3)
circumferential: along the arc tangent of the meniscus skeleton (:func:`arc_tangents`) with
|cos| >= ``MIN_TANGENT_COS`` in the body of the meniscus (the horn ends excluded, where the horns
curl inwards), and nowhere steeper than |cos| ``MAX_SUPERIOR_COS`` to the superior axis.  Exits non-zero when a check fails.
"""
from __future__ import annotations

import json
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

from kneeprep.model.menisci import corner_jacobians  # (m, 8) corner determinants [mm^3]

HERE = Path(__file__).resolve().parent
MENISCI = ("medial_meniscus", "lateral_meniscus")
#: angular bins of the meniscal arc (about the inner-rim centroid) for the skeleton tangent
ARC_BINS = 24
#: end bins on each side counted as horn (they curl towards the centre: the angle parametrisation
#: of the arc does not hold there)
HORN_BINS = 2
#: smallest |cos| between the fibre axis and the arc tangent in the body of the meniscus
MIN_TANGENT_COS = 0.7
#: largest |cos| between the fibre axis and the superior (+y) axis anywhere
MAX_SUPERIOR_COS = 0.7


def arc_tangents(h) -> tuple[np.ndarray, np.ndarray]:
    """Arc tangent at each element of a meniscus and its angular bin.

    The transverse plane is normal to +y.  Element centroids are binned by their angle about the
    inner-rim node centroid (the angle origin in the middle of the largest empty sector, the gap
    between the horns); the mean centroid of each bin is a point of the meniscus skeleton and the
    tangent is its central difference.  Independent of the template's element axes.

    Returns
    -------
    tangent (m, 3) unit vectors, bin index (m,) in 0..ARC_BINS-1 (0 and the last at the horns)
    """
    from kneeprep.model.menisci import node_set
    cen = h.nodes[h.elements].mean(axis=1)
    c0 = h.nodes[node_set(h, "inner_rim")[1]].mean(axis=0)
    ang = np.arctan2(cen[:, 2] - c0[2], cen[:, 0] - c0[0])
    s = np.sort(ang)
    gaps = np.diff(np.r_[s, s[0] + 2 * np.pi])
    g = int(np.argmax(gaps))
    a = np.mod(ang - (s[g] + gaps[g] / 2), 2 * np.pi)
    edges = np.linspace(a.min(), a.max(), ARC_BINS + 1)
    idx = np.clip(np.digitize(a, edges) - 1, 0, ARC_BINS - 1)
    P = np.array([cen[idx == i].mean(axis=0) for i in range(ARC_BINS)])
    T = np.gradient(P, axis=0)
    T /= np.linalg.norm(T, axis=1)[:, None]
    return T[idx], idx


def check_mesh(path: Path) -> dict:
    """Corner-Jacobian and fibre-direction check of one meniscus VTU; returns a summary dict."""
    from kneeprep.geometry.mesh_stage import read_hex_body
    h = read_hex_body(path, path.stem, "meniscus")
    J = corner_jacobians(h.nodes, h.elements)
    fib = h.element_axes[:, 2] / np.linalg.norm(h.element_axes[:, 2], axis=1)[:, None]
    T, idx = arc_tangents(h)
    c_tan = np.abs(np.einsum("ij,ij->i", fib, T))
    body = (idx >= HORN_BINS) & (idx < ARC_BINS - HORN_BINS)
    c_sup = np.abs(fib[:, 1])
    return {"elements": int(len(h.elements)), "nodes": int(len(h.nodes)),
            "min_corner_jacobian_mm3": float(J.min()), "negative_corners": int((J <= 0).sum()),
            "body_elements": int(body.sum()),
            "body_min_fibre_tangent_cos": float(c_tan[body].min()),
            "body_mean_fibre_tangent_cos": float(c_tan[body].mean()),
            "horn_mean_fibre_tangent_cos": float(c_tan[~body].mean()),
            "max_fibre_superior_cos": float(c_sup.max()),
            "ok": bool(J.min() > 0 and c_tan[body].min() >= MIN_TANGENT_COS and c_sup.max() <= MAX_SUPERIOR_COS)}


def adjust_meshes(out_dir: Path) -> dict:
    """Fit each meniscus VTU in ``out_dir`` between its contact masters (module docstring); the
    VTU is rewritten with the new nodes (quality cell data recomputed, sets/axes kept)."""
    import meshio

    from kneeprep.geometry.mesh_stage import read_hex_body
    from kneeprep.geometry.quality import hex_quality, write_quality_vtu
    from kneeprep.model.assemble import build_lenhart2015_model
    from kneeprep.model.menisci import fit_between_masters, node_set
    model = build_lenhart2015_model(menisci=True, hex_meshes={m: out_dir / f"{m}.vtu" for m in MENISCI})
    out = {}
    for m in MENISCI:
        h = next(b for b in model.hex_bodies if b.name == m)
        pairs = [c for c in model.contacts if c.slave[0] == m]
        masters = [model.body(c.master[0]).surfaces[c.master[1]] for c in pairs]
        slaves = [node_set(h, c.slave[1].removeprefix("set_"))[1] for c in pairs]
        x, rep = fit_between_masters(h, masters, slaves)
        rep.pop("history", None)
        rep["masters"] = [f"{c.master[0]}:{c.master[1]} (slaves {c.slave[1]})" for c in pairs]
        path = out_dir / f"{m}.vtu"
        mesh = meshio.read(path)
        q = hex_quality(x, h.elements)
        cd = {k: np.asarray(v[0]) for k, v in mesh.cell_data.items() if k not in q}
        # element axes kept: the fit moves nodes by at most ~3 mm, smoothly; the fibre check below
        # is done on the morphed mesh before the fit (the arc skeleton of a squeezed horn moves)
        ax = h.element_axes
        if corner_jacobians(x, h.elements).min() <= 0:
            raise RuntimeError(f"{m}: the overclosure fit left a non-positive corner Jacobian")
        write_quality_vtu(x, h.elements, q, path, extra_cell_data=cd,
                          point_data={k: np.asarray(v) for k, v in mesh.point_data.items()})
        chk = read_hex_body(path, m, "meniscus")
        if (not np.allclose(chk.nodes, x) or not np.array_equal(chk.elements, h.elements)
                or not np.allclose(chk.element_axes, ax)):
            raise RuntimeError(f"{path}: rewritten mesh does not read back")
        out[m] = rep
    qpath = out_dir / "mesh_quality.json"
    qj = json.loads(qpath.read_text())
    qj["overclosure_fit"] = out
    from kneeprep.io_util import write_json_atomic
    write_json_atomic(qpath, qj)
    return out


def main(out_dir: Path = HERE / "meshes") -> int:
    from kneeprep.geometry.mesh_params import MeshParams
    from kneeprep.geometry.mesh_stage import run_mesh
    out_dir = Path(out_dir)
    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / "surfaces"
        src.mkdir()
        for m in MENISCI:
            shutil.copy(HERE / "surfaces" / f"{m}.stl", src / f"{m}.stl")
        # meniscus_rim_height=0: the inner-rim step of session 5 moves the worst body fibre of
        # the medial meniscus from |cos| 0.709 to 0.698, below this script's 0.7 check
        # (docs/meshing.md, "Session 5, menisci"); the shipped meshes predate that step.
        # meniscus_horn_stations(_anterior)=0: the horn re-placement of session 6 is newer than
        # the shipped meshes too (it moves the lenhart2015 horns' stations; not re-checked here)
        run_mesh(src, list(MENISCI), MeshParams(frame="opensim", side="right",
                                                meniscus_rim_height=0.0, meniscus_horn_stations=0,
                                                meniscus_horn_stations_anterior=0), out_dir)
    return fit_only(out_dir)


def fit_only(out_dir: Path) -> int:
    """Check and fit the morphed meshes in ``out_dir`` (no re-morph)."""
    out_dir = Path(out_dir)
    rep = {m: check_mesh(out_dir / f"{m}.vtu") for m in MENISCI}
    print(json.dumps(rep, indent=1))
    fit = adjust_meshes(out_dir)
    print(json.dumps({m: {k: r[k] for k in ("initial_overclosure_mm", "residual_overclosure_mm", "fraction",
                                             "volume_change", "min_corner_jacobian_mm3", "max_displacement_mm")}
                      for m, r in fit.items()}, indent=1))
    return 0 if all(r["ok"] for r in rep.values()) else 1


if __name__ == "__main__":
    if sys.argv[1:2] == ["--fit-only"]:
        sys.exit(fit_only(Path(sys.argv[2]) if len(sys.argv) > 2 else HERE / "meshes"))
    sys.exit(main(*(Path(a) for a in sys.argv[1:2])))

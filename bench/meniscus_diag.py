"""Where the meniscus meshes lose quality: scaled Jacobian after each step of morph_template
(alignment, non-rigid registration, guarded projection, final), how far each station's border
nodes are from a plane after the projection, and where the poor elements of the final mesh
are (horns = first / last 15 % of the stations, inner-rim column j = 0), and the station
spacing along the inner rim against the periphery.

    python bench/meniscus_diag.py [--data pymskt,lenhart2015] [--structures a,b]
                                  [--sections '{"n_end": 1, ...}']

``--sections`` switches kneeprep.geometry.morph.MENISCUS_STATIONS on with those options
(kneeprep.geometry.meniscus_fit.place_sections) for the run.  Element index e of the template
-> (k height, j radial, i circumferential) = np.unravel_index(e, (n_height, n_radial, n_circ)).
"""
from __future__ import annotations

import argparse
import json
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
FRAMES = {"pymskt": "LPS", "lenhart2015": "opensim"}


def _stats(M, X, el):
    sj = M._scaled_jacobian(X, el)
    return sj, f"min {sj.min():.3f} p1 {np.quantile(sj, 0.01):.3f} <0.5 {100 * (sj < 0.5).mean():4.1f} %"


def run(ds: str, s: str, sections: dict | None):
    import kneeprep.geometry.morph as M
    from kneeprep.geometry.mesh_params import MeshParams
    from kneeprep.geometry.mesh_stage import _read_stl
    from kneeprep.geometry.templates import load_template
    t = load_template(s)
    nc, nr, nh = (t.params[k] for k in ("n_circ", "n_radial", "n_height"))
    snaps = {}
    orig = {n: getattr(M, n) for n in ("nonrigid", "project_guarded")}

    def nonrigid(X, *a, **k):
        snaps["align"] = X.copy()
        Y = orig["nonrigid"](X, *a, **k)
        snaps["nonrigid"] = Y.copy()
        return Y

    def project_guarded(X, *a, **k):
        Y = orig["project_guarded"](X, *a, **k)
        snaps.setdefault("project", Y.copy())
        return Y

    M.nonrigid, M.project_guarded = nonrigid, project_guarded
    on0, opts0 = M.MENISCUS_STATIONS, M.MENISCUS_STATIONS_OPTS
    if sections is not None:
        M.MENISCUS_STATIONS, M.MENISCUS_STATIONS_OPTS = True, sections
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            r = M.morph_template(t, _read_stl(ROOT / "tests/data/meshing" / ds / f"{s}.stl"),
                                 None, MeshParams(frame=FRAMES[ds]), s)
    finally:
        M.nonrigid, M.project_guarded = orig["nonrigid"], orig["project_guarded"]
        M.MENISCUS_STATIONS, M.MENISCUS_STATIONS_OPTS = on0, opts0
    snaps["final"] = r.nodes
    print(f"## {ds} {s}" + (" (sections on)" if sections is not None else ""))
    for k in ("align", "nonrigid", "project", "final"):
        print(f"  {k:9s} {_stats(M, snaps[k], t.elements)[1]}")
    G = np.arange(len(t.nodes)).reshape(nh + 1, nr + 1, nc + 1)
    for step in ("align", "nonrigid", "project"):
        dev, tilt = [], []
        Xp = snaps[step]
        C = Xp[G].mean(axis=(0, 1))  # station centroids (nc + 1, 3)
        for i in range(1, nc):
            lp = np.concatenate([G[0, :, i], G[1:, -1, i], G[-1, -2::-1, i], G[-2:0:-1, 0, i]])
            Q = Xp[lp]; Q = Q - Q.mean(0)
            n = np.linalg.svd(Q, full_matrices=False)[2][-1]
            dev.append(np.abs(Q @ n).max())
            tg = C[i + 1] - C[i - 1]
            tilt.append(np.degrees(np.arccos(min(1.0, abs(n @ tg) / np.linalg.norm(tg)))))
        sp = np.linalg.norm(np.diff(C, axis=0), axis=1)
        print(f"  stations after {step}: border off the best-fit plane median "
              f"{np.median(dev):.2f} / max {np.max(dev):.2f} mm; plane tilted from the "
              f"centreline normal median {np.median(tilt):.0f} / max {np.max(tilt):.0f} deg; "
              f"spacing {sp.min():.2f}-{sp.max():.2f} mm")
    sj = M._scaled_jacobian(r.nodes, t.elements).reshape(nh, nr, nc)
    nhorn = max(1, int(round(0.15 * nc)))
    horn = np.zeros(nc, bool); horn[:nhorn] = True; horn[-nhorn:] = True
    bad = sj < 0.5
    print(f"  final elements < 0.5: {bad.sum()} of {sj.size}: horns {bad[:, :, horn].sum()} "
          f"({horn.sum()} of {nc} stations), middle {bad[:, :, ~horn].sum()}; inner-rim column "
          f"j=0 {bad[:, 0].sum()}; min SJ horns {sj[:, :, horn].min():.3f}, middle "
          f"{sj[:, :, ~horn].min():.3f}")
    # station spacing along the inner rim against the periphery (mid-height lines) over the
    # horns: a fan converging at the inner edge (template end caps short of the target's horn
    # tips, session 4) shows as inner / outer ratios far below the middle of the arc's
    X = r.nodes
    si = np.linalg.norm(np.diff(X[G[:, 0]].mean(0), axis=0), axis=1)
    so = np.linalg.norm(np.diff(X[G[:, -1]].mean(0), axis=0), axis=1)
    ratio = si / np.maximum(so, 1e-12)
    print(f"  inner-rim / periphery station spacing: horns min {ratio[horn].min():.2f} median "
          f"{np.median(ratio[horn]):.2f}, middle median {np.median(ratio[~horn]):.2f}")
    rep = r.report
    print(f"  report: min SJ {rep['quality']['scaled_jacobian_min']:.3f}, p1 "
          f"{rep['quality']['scaled_jacobian_p1']:.3f}, AR {rep['quality']['aspect_ratio_max']:.1f}, "
          f"max distance {rep['distance_mm']['mesh_to_target']['max']:.2f} mm, volume "
          f"{100 * rep['volume_error']:+.1f} %, not met: "
          f"{', '.join(k for k, v in rep['checks'].items() if not v) or '-'}", flush=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=",".join(FRAMES))
    ap.add_argument("--structures", default="medial_meniscus,lateral_meniscus")
    ap.add_argument("--sections", default=None, help="JSON options of place_sections")
    a = ap.parse_args(argv)
    sec = json.loads(a.sections) if a.sections is not None else None
    for ds in a.data.split(","):
        for s in a.structures.split(","):
            run(ds, s, sec)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

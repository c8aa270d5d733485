"""Open-plate rim layout under vertex noise (session 7, S7-H5): the neck cut of the rim curve
chosen on a smoothed copy (kneeprep.geometry.plate_relax.cut_necks_smoothed) and the evened
rim spacing of the open templates (MeshParams.open_template_even)."""
import numpy as np
import pytest
from scipy.spatial import cKDTree

from kneeprep.geometry import morph as M
from kneeprep.geometry import plate_relax as R
from kneeprep.geometry.mesh_params import MeshParams
from kneeprep.geometry.rimline import RimLoop
from kneeprep.geometry.templates import load_open_template


def _lenhart_medial_rim_loops(seeds):
    """Rim curves (neck 2 mm, sigma 0.5 mm) of the lenhart2015 medial tibial sheet trimmed at
    0.322 mm cartilage thickness (the open template's trim there), with 1e-3 mm Gaussian noise
    on the merged sheet vertices (seed None: exact)."""
    from pathlib import Path

    import trimesh
    data = Path(__file__).resolve().parent / "data" / "meshing" / "lenhart2015"
    b = trimesh.load(data / "tibia.stl", file_type="stl", process=True, force="mesh")
    bone = M.Surface(np.asarray(b.vertices, float), np.asarray(b.faces, np.int64))
    out = []
    for seed in seeds:
        m = trimesh.load(data / "medial_tibial_cartilage.stl", file_type="stl", process=True,
                         force="mesh")
        v = np.asarray(m.vertices, float)
        if seed is not None:
            v = v + np.random.default_rng(seed).normal(0.0, 1e-3, v.shape)
        tgt = M.Surface(v, np.asarray(m.faces, np.int64))
        keep = bone.closest(tgt.centroid)[1] >= 0.322
        top = M._largest_piece(tgt.subset(keep))
        out.append(R.sheet_rim_loop(top, neck=2.0, sigma=0.5, onto=tgt.closest))
    return out


def _spread(loops):
    """Largest distance [mm] of a point of the first loop from each of the others."""
    return max(cKDTree(o.pts).query(loops[0].pts)[0].max() for o in loops[1:])


def test_neck_cut_does_not_follow_the_noise(monkeypatch):
    """The lenhart2015 medial tibial sheet: its rim curve bridges the posterior-medial slit
    (a 27 mm detour).  Cut on the raw boundary walk, two pairs 0.07 mm of arc apart are the
    longest detour and 1e-3 mm of vertex noise picks one or the other (seeds 0 and 3 of
    {exact, 0, 1, 3}: the curve moves by 1.5 mm, 0.25-0.4 points of volume); chosen on the
    walk smoothed by 0.25 mm every curve is within 0.1 mm of the exact one."""
    seeds = [None, 0, 1, 3]
    assert R.NECK_PRESMOOTH > 0
    new = _lenhart_medial_rim_loops(seeds)
    assert all(len(info["cut_mm"]) == 1 and info["cut_mm"][0] > 20 for _, info in new)
    assert _spread([lp for lp, _ in new]) < 0.1
    monkeypatch.setattr(R, "NECK_PRESMOOTH", 0.0)  # the session-6 cut on the raw walk
    old = _lenhart_medial_rim_loops(seeds)
    assert _spread([lp for lp, _ in old]) > 1.0


def _notched_square(side=10.0, notch_w=0.5, notch_d=4.0, ds=0.02):
    """Closed curve: a square with a rectangular notch (width notch_w, depth notch_d) in the
    middle of its bottom side, sampled every ~ds mm (z = 0)."""
    h = side / 2
    a, b = -notch_w / 2, notch_w / 2
    corners = np.array([[-h, -h], [a, -h], [a, -h + notch_d], [b, -h + notch_d], [b, -h],
                        [h, -h], [h, h], [-h, h]])
    pts = []
    for p, q in zip(corners, np.roll(corners, -1, axis=0)):
        n = max(1, int(np.ceil(np.linalg.norm(q - p) / ds)))
        t = np.arange(n)[:, None] / n
        pts.append(p + t * (q - p))
    P = np.concatenate(pts)
    return np.column_stack([P, np.zeros(len(P))])


def test_cut_necks_smoothed_drops_the_notch():
    """The notch (0.5 mm wide, 4 mm deep) is a neck of 1 mm: the longest detour between two
    points closer than 1 mm runs from 0.25 mm left of the notch to 0.25 mm right of it on the
    bottom side (8.5 mm of notch + 2 x 0.25 mm), and the curve without it is the square's
    40 mm (the 1 mm chord replaces 1 mm of bottom side)."""
    P = _notched_square()
    out, cut = R.cut_necks_smoothed(P, neck=1.0, sigma=0.25)
    assert len(cut) == 1
    assert cut[0] == pytest.approx(9.0, abs=0.05)
    assert RimLoop(out).length == pytest.approx(40.0, abs=0.05)
    # nothing of the notch is left but its mouth (points within 1 mm of the bottom side)
    in_notch = (np.abs(out[:, 0]) < 0.3) & (out[:, 1] > -4.0) & (out[:, 1] < 0.0)
    assert not in_notch.any()
    assert (np.abs(P[:, 0]) < 0.3).sum() > 100  # (the notch was sampled)
    # no neck: the curve back unchanged
    same, none = R.cut_necks_smoothed(P, neck=0.2, sigma=0.25)
    assert none == [] and np.array_equal(same, P)
    with pytest.raises(ValueError, match="sigma"):
        R.cut_necks_smoothed(P, neck=1.0, sigma=0.0)


def test_open_template_rim_nodes_are_evened(plate_sheet):
    """With the open template the rim nodes get ``open_template_even`` sweeps of arc-length
    evening (1000: their spacing along the rim curve within 5 % of even), the structure's own
    template keeps ``open_plate_even``."""
    t, sheet, bone = plate_sheet
    ot = load_open_template("medial_tibial_cartilage")
    rep = M.morph_template(t, sheet, bone, MeshParams(frame="opensim"), open_template=ot).report
    o = rep["open_plate_relax"]
    assert o["options"]["n_even"] == MeshParams().open_template_even == 1000
    lo, med, hi = o["placement"]["spacing_mm"]
    assert hi / lo < 1.05 and rep["quality"]["n_inverted"] == 0
    rep2 = M.morph_template(t, sheet, bone, MeshParams(frame="opensim")).report
    assert rep2["open_template"] is None
    assert rep2["open_plate_relax"]["options"]["n_even"] == MeshParams().open_plate_even


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 3])
def test_lenhart2015_medial_tibial_cartilage_with_vertex_noise(tmp_path, seed):
    """The lenhart2015 medial tibial sheet with 1e-3 mm Gaussian noise on its merged vertices
    (seeds 0 and 3 read -1.86 / -2.06 % volume in session 6: the neck cut at the
    posterior-medial slit flipped and the rim layout followed the anchors): every target met."""
    import json
    import shutil
    import warnings
    from pathlib import Path

    import trimesh

    from kneeprep.geometry.mesh_stage import run_mesh
    data = Path(__file__).resolve().parent / "data" / "meshing" / "lenhart2015"
    s = "medial_tibial_cartilage"
    src = tmp_path / "surfaces"; src.mkdir()
    shutil.copy(data / "tibia.stl", src / "tibia.stl")
    m = trimesh.load(data / f"{s}.stl", file_type="stl", process=True, force="mesh")
    m.vertices += np.random.default_rng(seed).normal(0, 1e-3, m.vertices.shape)
    m.export(src / f"{s}.stl")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = run_mesh(src, [s], MeshParams(frame="opensim"), tmp_path / "mesh")
    rep = json.loads(Path(res["quality"]).read_text())["structures"][s]
    assert all(rep["checks"].values()), (rep["checks"], rep["quality"], rep["volume_error"])

"""Tests of kneeprep.geometry.closed_patellar: the patellar template on a closed target
(``closed_patellar_relayout``)."""
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from test_morph import _boundary_surface  # noqa: E402


def _patellar_plate():
    """The patellar template's own boundary as a closed target (mm, template frame),
    triangles outward."""
    from kneeprep.geometry.templates import load_template
    t = load_template("patellar_cartilage")
    v, f = _boundary_surface(t)
    c = v.mean(0)
    if np.einsum("ij,ij->i", v[f[:, 0]] - c, np.cross(v[f[:, 1]] - c, v[f[:, 2]] - c)).sum() < 0:
        f = f[:, ::-1]
    return t, v, f


def test_applies_only_to_the_closed_patellar_plate():
    from kneeprep.geometry.closed_patellar import applies, effective_params
    from kneeprep.geometry.mesh_params import MeshParams
    from kneeprep.geometry.templates import load_template
    on = MeshParams(closed_patellar_relayout=True)
    off = MeshParams(closed_patellar_relayout=False)
    pat, tib = load_template("patellar_cartilage"), load_template("medial_tibial_cartilage")
    fem = load_template("femoral_cartilage")
    assert applies(pat, False, on)
    assert applies(pat.mirrored(), False, on)
    assert not applies(pat, True, on)      # an open articular sheet keeps the open-plate path
    assert not applies(pat, False, off)
    assert not applies(tib, False, on) and not applies(fem, False, on)
    q = effective_params(MeshParams(closed_patellar_relayout=True, closed_patellar_bay_width=4.0,
                                    closed_patellar_rim_thickness=0.45, rim_thickness=0.6,
                                    close_tunnels=False))
    assert q.close_tunnels and q.tunnel_bay_width == 4.0 and q.rim_thickness == 0.45
    # the targets and everything else are the caller's
    for k in ("min_scaled_jacobian", "scaled_jacobian_p1", "max_aspect_ratio",
              "max_mean_distance", "max_max_distance", "max_volume_error", "frame",
              "tunnel_min_area", "face_fit_iterations"):
        assert getattr(q, k) == getattr(on, k)


@pytest.mark.slow
def test_closed_patellar_path_on_the_template_plate(monkeypatch):
    """On a closed target that is the patellar template's own shape (no tunnel, no bay) the
    path lays both faces out by the disk map (every template rim node an anchor of the rim
    correspondence, no node outside the cut-out parts), puts the rim columns' inner nodes on
    the side wall, and meets every issue-3 target; the sliding fit (option off) is not
    changed by the option's existence (its report has no closed_patellar entry).

    The path's own placement is tested, without the gradient-based optimisation that follows
    it by default (global_opt, session 10): that optimisation keeps the side nodes on the wall
    (5e-15 mm), but the least-squares face fit after it then leaves them up to 0.054 mm off
    (0.029 mm without it); test_global_opt_after_the_closed_patellar_path covers it."""
    from kneeprep.geometry import global_opt
    monkeypatch.setattr(global_opt, "ON_CLOSED", False)
    from kneeprep.geometry.mesh_params import MeshParams
    from kneeprep.geometry.morph import morph_template
    from kneeprep.model.model import TriSurface
    t, v, f = _patellar_plate()
    res = morph_template(t, TriSurface(v, f), None,
                         MeshParams(frame="opensim", closed_patellar_relayout=True))
    r = res.report
    assert r["closed_patellar"] == dict(faces_mapped=True, rim_columns_on_side=True)
    sm = r["sheet_map"]
    n_rim = sm["n_rim"]
    assert n_rim == 64 and sm["n_anchors"] == n_rim and sm["n_outside"] == 0
    assert sm["deep"]["n_anchors"] == n_rim and sm["deep"]["n_outside"] == 0
    assert r["target_repair"] is None  # nothing to plug
    assert r["quality"]["n_inverted"] == 0
    assert r["all_checks_pass"], r["checks"]
    # the rim columns' middle nodes lie on the target's side wall
    from kneeprep.geometry.morph import Surface, template_columns
    cols = template_columns(res.elements, len(res.nodes))
    rim = np.isin(cols[:, -1], res.node_sets["side"])
    mid = cols[rim, 1]
    assert len(mid) == n_rim
    d = Surface(v, f).closest(res.nodes[mid], exact=True)[1]
    assert d.max() < 0.05, d.max()
    off = morph_template(t, TriSurface(v, f), None,
                         MeshParams(frame="opensim", closed_patellar_relayout=False))
    assert off.report.get("closed_patellar") is None
    # the default since session 11: the same path
    dflt = morph_template(t, TriSurface(v, f), None, MeshParams(frame="opensim"))
    assert dflt.report["closed_patellar"] == r["closed_patellar"]


@pytest.mark.slow
def test_global_opt_after_the_closed_patellar_path(monkeypatch):
    """The gradient-based optimisation (global_opt) after the closed patellar path, on the
    template's own shape: every issue-3 target still met, and the elements better than without
    it (measured: min SJ 0.618 -> 0.865, AR 8.3 -> 5.9)."""
    from kneeprep.geometry import global_opt
    from kneeprep.geometry.mesh_params import MeshParams
    from kneeprep.geometry.morph import morph_template
    from kneeprep.model.model import TriSurface
    t, v, f = _patellar_plate()
    rep = {}
    for on in (False, True):
        monkeypatch.setattr(global_opt, "ON_CLOSED", on)
        rep[on] = morph_template(t, TriSurface(v, f), None, MeshParams(
            frame="opensim", closed_patellar_relayout=True)).report
    assert rep[False]["global_opt"] is None
    g = rep[True]["global_opt"]
    assert g["kept"] > 0 and g["key_after"] < g["key_before"]
    assert rep[True]["all_checks_pass"], rep[True]["checks"]
    q0, q1 = rep[False]["quality"], rep[True]["quality"]
    assert q1["scaled_jacobian_min"] > q0["scaled_jacobian_min"] + 0.1
    assert q1["aspect_ratio_max"] < q0["aspect_ratio_max"]


def test_under_weights_and_stand_under():
    """Weights ramp linearly from ``start`` edges in to ``start + ramp`` edges in; on a plane the
    deep nodes move exactly that fraction of the way to the points under their articular
    nodes."""
    from kneeprep.geometry.closed_patellar import stand_under, under_weights
    w = under_weights(np.array([0, 1, 2, 3, 4, 6, 9]), 2.0, 4.0)
    assert np.allclose(w, [0, 0, 0, 0.25, 0.5, 1, 1])
    assert not under_weights(np.arange(5), 1.0, 0.0).any()   # ramp 0 = off
    rng = np.random.default_rng(0)
    D = np.c_[rng.uniform(-5, 5, (20, 2)), np.zeros(20)]
    Q = np.c_[rng.uniform(-5, 5, (20, 2)), np.zeros(20)]
    wt = rng.uniform(0, 1, 20)
    plane = lambda x: (np.c_[x[:, :2], np.zeros(len(x))],)  # noqa: E731  (closest point on z = 0)
    assert np.allclose(stand_under(D, Q, wt, plane), D + wt[:, None] * (Q - D))
    # off the plane: the moved point is put back on it
    Q2 = Q + [0, 0, 1.0]
    assert np.allclose(stand_under(D, Q2, wt, plane)[:, 2], 0.0)


def _flat_sheet_with_peninsula():
    """A flat 20 x 20 mm sheet (0.5 mm grid) with a 3 x 10 mm peninsula on one side
    (morph.Surface): the cut at radius 2.5 mm takes the peninsula (30 mm^2) off."""
    from kneeprep.geometry.morph import Surface
    h = 0.5
    xs = np.arange(0, 30 + h / 2, h); ys = np.arange(0, 20 + h / 2, h)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    v = np.c_[gx.ravel(), gy.ravel(), np.zeros(gx.size)]
    nx, ny = len(xs), len(ys)
    f = []
    for i in range(nx - 1):
        for j in range(ny - 1):
            cx, cy = xs[i] + h / 2, ys[j] + h / 2
            if cx > 20 and not (8.5 < cy < 11.5):
                continue
            a, b, c, d = i * ny + j, (i + 1) * ny + j, (i + 1) * ny + j + 1, i * ny + j + 1
            f += [[a, b, c], [a, c, d]]
    f = np.array(f)
    used = np.unique(f)
    remap = -np.ones(len(v), int); remap[used] = np.arange(len(used))
    return Surface(v[used], remap[f])


def test_patellar_sheet_keeps_its_peninsulas(monkeypatch):
    """The patellar path's part sheet uses its own PENINSULA_RADIUS (0: nothing cut), not the
    closed femoral path's CLOSED_PENINSULA_RADIUS; with a radius of 2.5 mm it cuts the 3 mm wide
    peninsula (30 mm^2) and replaces the column fit's part and rim line."""
    from types import SimpleNamespace
    from kneeprep.geometry import closed_femoral, closed_patellar
    s = _flat_sheet_with_peninsula()
    area = s.area
    monkeypatch.setattr(closed_femoral, "CLOSED_PENINSULA_RADIUS", 2.5)
    cf = SimpleNamespace(top_surf=s, top_rim=None, bot_surf=s, bot_rim=None)
    sh, info = closed_patellar._sheet(cf, "top")
    assert abs(sh.area - area) < 1e-9 and "peninsulas" not in info and cf.top_rim is None
    monkeypatch.setattr(closed_patellar, "PENINSULA_RADIUS", 2.5)
    sh, info = closed_patellar._sheet(cf, "top")
    assert info["peninsulas"]["pieces_cut"] == 1
    assert 25.0 < area - sh.area < 36.0, area - sh.area
    assert cf.top_surf is sh and cf.top_rim is not None and cf.bot_surf is s

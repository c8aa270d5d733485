"""Tests of the hex templates (kneeprep.geometry.templates, templates/)."""
import json
from pathlib import Path

import numpy as np
import pytest

from kneeprep.geometry import templates as T
from kneeprep.geometry.quality import hex_quality
from kneeprep.structures import CARTILAGES, MENISCI

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module", params=CARTILAGES + MENISCI)
def tpl(request):
    return T.load_template(request.param)


def test_template_elements_are_valid(tpl):
    q = hex_quality(tpl.nodes, tpl.elements)
    assert (q["jacobian"] > 0).all()
    assert q["scaled_jacobian"].min() > 0.5
    assert q["aspect_ratio"].max() < 6
    # closed, consistently oriented boundary: the divergence theorem on the outward boundary
    # quads (split in triangles) gives the element volume sum
    q4 = np.concatenate([T.face_nodes(tpl.elements, tpl.surfaces[p]) for p in tpl.face_parts])
    x = tpl.nodes
    vol = sum(np.einsum("ij,ij->i", x[q4[:, 0]], np.cross(x[q4[:, a]], x[q4[:, b]])).sum() / 6
              for a, b in ((1, 2), (2, 3)))
    assert vol == pytest.approx(q["volume"].sum(), rel=1e-3)
    assert len(np.concatenate([tpl.surfaces[p] for p in tpl.face_parts])) == \
        len(T.boundary_faces(tpl.elements))


def test_template_sets(tpl):
    if tpl.kind == "meniscus":
        need = ["superior", "inferior", "periphery", "anterior_horn", "posterior_horn"]
        for k in need:
            assert len(tpl.node_sets[k]) > 0
        for k in ["superior", "inferior", "periphery", "anterior_horn", "posterior_horn"]:
            assert len(tpl.element_sets[k]) > 0
        assert set(tpl.surfaces) >= {"superior", "inferior", "periphery"}
    else:
        for k in ("articular", "deep", "side"):
            assert len(tpl.node_sets[k]) > 0 and len(tpl.element_sets[k]) > 0
            assert len(tpl.surfaces[k]) > 0
        # at least 2 elements through the thickness: columns of >= 3 nodes
        from kneeprep.geometry.morph import template_columns
        cols = template_columns(tpl.elements, len(tpl.nodes))
        assert cols.shape[1] - 1 >= 2
        assert set(cols[:, 0]) <= set(tpl.node_sets["deep"])
        assert set(cols[:, -1]) <= set(tpl.node_sets["articular"])


def test_element_axes(tpl):
    ax = tpl.element_axes
    assert np.allclose(np.einsum("mij,mkj->mik", ax, ax), np.eye(3), atol=1e-9)
    assert np.allclose(np.linalg.det(ax), 1.0)
    if tpl.kind == "meniscus":
        c = tpl.nodes[tpl.elements].mean(1)
        radial = c * np.array([1, 0, 1.0]); radial /= np.linalg.norm(radial, axis=1, keepdims=True)
        a3 = ax[:, 2]
        if "horn_straight" not in tpl.params:  # circular arc: circumferential, not radial
            assert np.abs((a3 * radial).sum(1)).max() < 0.15
        # along the arc (legs included): the mean of the element's four circumferential
        # edges, station i -> i + 1 of the structured block (the posterior widening tilts
        # them up to ~25 deg off the tangent)
        from kneeprep.geometry.meniscus_fit import meniscus_grid
        G = meniscus_grid(tpl); nh, nr, nc = (s - 1 for s in G.shape)
        k, j, i = np.unravel_index(np.arange(len(tpl.elements)), (nh, nr, nc))
        e = sum(tpl.nodes[G[k + a, j + b, i + 1]] - tpl.nodes[G[k + a, j + b, i]]
                for a in (0, 1) for b in (0, 1))
        e /= np.linalg.norm(e, axis=1, keepdims=True)
        assert np.abs((a3 * e).sum(1)).min() > 0.85
        assert np.abs(a3[:, 1]).max() < 1e-9                  # and horizontal
        assert np.allclose(ax[:, 1], [0, 1, 0])                # axis 2 superior


def test_meniscus_horns_at_the_ends():
    t = T.load_template("medial_meniscus")
    ca = t.nodes[t.elements[t.element_sets["anterior_horn"]]].mean((0, 1))
    cp = t.nodes[t.elements[t.element_sets["posterior_horn"]]].mean((0, 1))
    assert ca[0] > 0 > cp[0]  # template frame: +x anterior
    # medial meniscus opens laterally (+z for a right knee), lateral meniscus medially
    assert t.nodes[:, 2].mean() < 0
    assert T.load_template("lateral_meniscus").nodes[:, 2].mean() > 0


def test_mirrored_is_valid_and_mirror_image(tpl):
    m = tpl.mirrored()
    assert m.side == "left"
    assert np.allclose(m.nodes, tpl.nodes * [1, 1, -1])
    assert (hex_quality(m.nodes, m.elements)["jacobian"] > 0).all()
    for k in tpl.surfaces:
        a = np.sort(T.face_nodes(tpl.elements, tpl.surfaces[k]), axis=1)
        b = np.sort(T.face_nodes(m.elements, m.surfaces[k]), axis=1)
        assert np.array_equal(a, b)
    assert np.allclose(np.linalg.det(m.element_axes), 1.0)


def test_stored_templates_match_the_generator():
    import importlib.util
    spec = importlib.util.spec_from_file_location("gen", ROOT / "templates" / "generate_templates.py")
    gen = importlib.util.module_from_spec(spec); spec.loader.exec_module(gen)
    params = json.loads((ROOT / "templates" / "template_params.json").read_text())["templates"]
    built = gen.build_all(params)
    for name, t in built.items():
        s = T.load_template(name)
        assert np.allclose(s.nodes, t.nodes, atol=1e-5)
        assert np.array_equal(s.elements, t.elements)
        assert s.params["n_layers" if "n_layers" in s.params else "n_height"] >= 2


def test_write_read_round_trip(tmp_path):
    t = T.load_template("lateral_meniscus")
    T.write_template(t, tmp_path / "x.vtu")
    r = T.read_template(tmp_path / "x.vtu")
    assert np.allclose(r.nodes, t.nodes) and np.array_equal(r.elements, t.elements)
    assert np.allclose(r.element_axes, t.element_axes)
    for k in t.node_sets:
        assert np.array_equal(r.node_sets[k], t.node_sets[k])
    for k in t.surfaces:
        assert np.array_equal(r.surfaces[k], t.surfaces[k][np.lexsort(t.surfaces[k].T[::-1])])


def test_missing_template_is_a_clear_error(tmp_path):
    from kneeprep.errors import MeshError
    with pytest.raises(MeshError, match="no template"):
        T.load_template("medial_meniscus", tmp_path)


def test_ring_grading_is_geometric():
    """ring_grading g: the radial widths of successive ring cells (along the template's x axis,
    where the ring's radial lines are straight) have the ratio g; same elements as g = 1."""
    p = dict(semi_ap=19.0, semi_ml=13.0, thickness=2.5, n_core=18, n_ring=6, n_layers=2)
    even = T.plate_template("a", **p)
    t = T.plate_template("b", **p, ring_grading=0.8)
    assert np.array_equal(t.elements, even.elements)
    x = t.nodes[(np.abs(t.nodes[:, 2]) < 1e-9) & (t.nodes[:, 1] < 1e-9) & (t.nodes[:, 0] > 0), 0]
    x = np.sort(x)[-7:]  # the ring's 7 node positions on the +x axis, core edge to rim
    w = np.diff(x)
    assert np.allclose(w[1:] / w[:-1], 0.8)
    assert x[-1] == pytest.approx(19.0)
    q = hex_quality(t.nodes, t.elements)
    assert (q["jacobian"] > 0).all() and q["scaled_jacobian"].min() > 0.5
    with pytest.raises(Exception, match="ring_grading"):
        T.plate_template("c", **p, ring_grading=0.0)


def test_trochlea_taper_narrows_the_trochlear_end():
    """trochlea_taper_ml c: the sheet's medial-lateral half-width is width/2 - c at the
    trochlear end (arc angle 60 deg), unchanged past the taper; same elements."""
    p = dict(radius=22.0, width_ml=70.0, arc_deg=250.0, thickness=2.5, n_arc=48, n_ml=30,
             n_layers=3, notch_ml=20.0, notch_arc_deg=140.0)
    flat = T.sheet_template("a", **p)
    t = T.sheet_template("b", **p, trochlea_taper_ml=8.0, trochlea_taper_deg=100.0)
    assert np.array_equal(t.elements, flat.elements)
    ang = np.rad2deg(np.arctan2(t.nodes[:, 1], t.nodes[:, 0]))
    end = np.abs(ang - 60.0) < 1e-6
    assert np.abs(t.nodes[end, 2]).max() == pytest.approx(35.0 - 8.0)
    far = (ang < -40.0 - 1e-6) | (ang > 90)   # past the taper (60 - 100 deg)
    assert np.abs(t.nodes[far, 2]).max() == pytest.approx(35.0)
    q = hex_quality(t.nodes, t.elements)
    assert (q["jacobian"] > 0).all() and q["scaled_jacobian"].min() > 0.5
    with pytest.raises(Exception, match="trochlea_taper_ml"):
        T.sheet_template("c", **p, trochlea_taper_ml=40.0)


def test_rim_refine_transition_is_conforming():
    """rim_refine 3: the outer ring row has 3 x the cells around (12 n_core rim cells, one per
    side face of each layer), joined to the coarse ring by 1:3 transition cells: every face is
    shared by two elements or on the boundary (closed boundary, volume by the divergence theorem
    = element volumes), every corner Jacobian positive, and the element count is the O-grid's
    plus the 4 transition quads and 3 fine quads per coarse outer cell."""
    p = dict(semi_ap=19.0, semi_ml=13.0, thickness=2.5, n_core=18, n_ring=6, n_layers=2,
             dome=-0.5, ring_grading=0.85)
    t = T.plate_template("a", **p, rim_refine=3, rim_fine_rows=1)
    n_core, n_ring, n_l = 18, 6, 2
    per_layer = n_core ** 2 + 4 * n_core * (n_ring - 2) + 4 * n_core * (4 + 3)
    assert len(t.elements) == n_l * per_layer
    assert len(t.surfaces["side"]) == n_l * 12 * n_core
    q = hex_quality(t.nodes, t.elements)
    assert (q["jacobian"] > 0).all() and q["scaled_jacobian"].min() > 0.5
    q4 = np.concatenate([T.face_nodes(t.elements, t.surfaces[k]) for k in t.face_parts])
    assert len(q4) == len(T.boundary_faces(t.elements))
    x = t.nodes
    vol = sum(np.einsum("ij,ij->i", x[q4[:, 0]], np.cross(x[q4[:, a]], x[q4[:, b]])).sum() / 6
              for a, b in ((1, 2), (2, 3)))
    assert vol == pytest.approx(q["volume"].sum(), rel=1e-9)
    # same outline and area as the plain O-grid of the same parameters (the rim polygon has 3 x
    # the vertices on the same ellipse, so its area is a little closer to pi a b)
    plain = T.plate_template("b", **p)
    assert q["volume"].sum() == pytest.approx(hex_quality(plain.nodes, plain.elements)
                                              ["volume"].sum(), rel=2e-3)
    for bad in (dict(rim_refine=2), dict(rim_refine=3, rim_fine_rows=5)):
        with pytest.raises(Exception, match="rim_"):
            T.plate_template("c", **p, **bad)

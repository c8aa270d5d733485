"""Tests of kneeprep.geometry.meniscus_fit (cross-section placement of meniscus blocks) and of
the meniscus template's horn taper option, with geometric answers."""
import numpy as np
import pytest

from kneeprep.errors import MeshError
from kneeprep.geometry import meniscus_fit as MF
from kneeprep.geometry import templates as T


def _polygon(corners, n_per_edge=30):
    c = np.asarray(corners, float)
    return np.vstack([np.linspace(c[i], c[(i + 1) % len(c)], n_per_edge, endpoint=False)
                      for i in range(len(c))])


def test_meniscus_grid_is_the_template_numbering():
    t = T.load_template("medial_meniscus")
    G = MF.meniscus_grid(t)
    nc, nr, nh = (t.params[k] for k in ("n_circ", "n_radial", "n_height"))
    assert G.shape == (nh + 1, nr + 1, nc + 1)
    # every station lies in a half-plane containing the superior (y) axis of the template
    for i in range(nc + 1):
        P = t.nodes[G[:, :, i].ravel()][:, [0, 2]]
        d = P[np.argmax(np.linalg.norm(P, axis=1))]
        assert np.abs(P[:, 0] * d[1] - P[:, 1] * d[0]).max() < 1e-9 * np.abs(P).max()
    # the grid's faces are the template's named node sets
    assert set(G[0].ravel()) == set(t.node_sets["inferior"].tolist())
    assert set(G[-1].ravel()) == set(t.node_sets["superior"].tolist())
    assert set(G[:, -1].ravel()) == set(t.node_sets["periphery"].tolist())
    assert set(G[:, 0].ravel()) == set(t.node_sets["inner_rim"].tolist())
    assert set(G[:, :, 0].ravel()) == set(t.node_sets["anterior_horn_end"].tolist())
    assert set(G[:, :, -1].ravel()) == set(t.node_sets["posterior_horn_end"].tolist())
    # element e -> (k, j, i) = unravel_index(e, (nh, nr, nc))
    k, j, i = np.unravel_index(123, (nh, nr, nc))
    assert set(t.elements[123].tolist()) == {G[a, b, c] for a in (k, k + 1) for b in (j, j + 1)
                                             for c in (i, i + 1)}
    # the mirrored (left-knee) template keeps the node numbering
    assert np.array_equal(MF.meniscus_grid(t.mirrored()), G)


def test_meniscus_grid_rejects_other_blocks():
    t = T.load_template("medial_tibial_cartilage")
    with pytest.raises(MeshError, match="meniscus params"):
        MF.meniscus_grid(t)
    m = T.load_template("medial_meniscus")
    m.params = dict(m.params, n_circ=m.params["n_circ"] - 1)
    with pytest.raises(MeshError, match="nodes, expected"):
        MF.meniscus_grid(m)


def test_coons_patch_reproduces_bilinear_and_template_stations():
    rng = np.random.default_rng(3)
    c = rng.normal(size=(4, 3))  # corners p00, p10 (j), p01 (k), p11
    u = np.linspace(0, 1, 9)[None, :, None]; v = np.linspace(0, 1, 5)[:, None, None]
    B = (1 - u) * (1 - v) * c[0] + u * (1 - v) * c[1] + (1 - u) * v * c[2] + u * v * c[3]
    P = MF.coons_patch(B[0], B[-1], B[:, 0], B[:, -1])
    assert np.abs(P - B).max() < 1e-12
    t = T.load_template("lateral_meniscus")
    G = MF.meniscus_grid(t)
    for i in (0, 17, 40):
        S = t.nodes[G[:, :, i]]
        P = MF.coons_patch(S[0], S[-1], S[:, 0], S[:, -1])
        assert np.abs(P - S).max() < 1e-9


def test_even_polyline():
    P = np.array([[0, 0, 0], [0.5, 0, 0], [3.0, 0, 0], [3.0, 0.2, 0], [3.0, 1.0, 0]])
    Q = MF.even_polyline(P)  # length 4: points at arc 0, 1, 2, 3, 4
    assert np.allclose(Q, [[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0], [3, 1, 0]])


def test_winslow_keeps_a_uniform_grid_and_unskews_a_sheared_one():
    a, b = np.meshgrid(np.linspace(0, 8, 9), np.linspace(0, 2, 5))
    P = np.stack([a, b], -1)
    assert np.abs(MF.winslow_smooth(P, 50) - P).max() < 1e-12
    # a parallelogram grid sheared inside a rectangle (interior lines leaning): the Winslow
    # sweeps straighten the interior toward the uniform grid of the same border
    Q = P.copy()
    Q[1:-1, 1:-1, 0] += 0.6 * np.sin(np.pi * Q[1:-1, 1:-1, 1] / 2)
    R = MF.winslow_smooth(Q, 200)
    assert np.abs(R - P).max() < 1e-3 < np.abs(Q - P).max()


def test_section_grid_on_a_wedge():
    # wedge section: outer wall a = 0 (height 4), bottom to the tip (8, 1.5), top back to (0, 4)
    L = _polygon([[0, 0], [8, 1.5], [0, 4]])
    P = MF.section_grid(L, 8, 4, h_cut=0.6)
    assert P.shape == (5, 9, 2)
    # thickness at a: (4 - 2.5 a / 8) - 1.5 a / 8 = 4 - a / 2 -> 0.6 at a = 6.8
    assert np.allclose(P[:, 0, 0], 6.8, atol=1e-6)
    assert np.allclose(P[[0, -1], 0, 1], [1.275, 1.875], atol=1e-6)
    assert np.allclose(P[:, -1], np.c_[np.zeros(5), np.linspace(0, 4, 5)], atol=1e-9)
    # bottom nodes on the bottom line b = 1.5 a / 8, evenly spaced
    assert np.allclose(P[0, :, 1], 1.5 * P[0, :, 0] / 8, atol=1e-9)
    assert np.allclose(np.diff(P[0, :, 0]), -6.8 / 8, atol=1e-6)
    assert MF._min_quad_sj(P) > 0.9
    with pytest.raises(ValueError, match="nowhere"):
        MF.section_grid(L, 8, 4, h_cut=5.0)


def test_chain_loops_and_contour_of_a_box():
    import trimesh

    from kneeprep.geometry.morph import Surface
    L = _polygon([[0, 0], [2, 0], [2, 1], [0, 1]], 5)
    S = np.stack([L, np.roll(L, -1, axis=0)], 1)
    S2 = np.concatenate([S, S + 10.0])[np.random.default_rng(0).permutation(2 * len(S))]
    loops = MF._chain_loops(S2)
    assert sorted(len(lp) for lp in loops) == [len(L), len(L)]
    assert all(abs(abs(MF._signed_area(lp)) - 2.0) < 1e-9 for lp in loops)
    box = trimesh.creation.box(extents=(4.0, 2.0, 6.0))
    tgt = Surface(box.vertices, box.faces)
    seg = MF._contour_2d(tgt, np.array([0.0, 0.0, 0.5]), np.array([0, 0, 1.0]),
                         np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), radius=10.0)
    lp = MF._chain_loops(seg)
    assert len(lp) == 1
    assert abs(abs(MF._signed_area(lp[0])) - 8.0) < 1e-9  # the 4 x 2 rectangle
    assert MF._span_at(seg, 1.0) == pytest.approx((-1.0, 1.0))


def _template_target(t):
    """The template's own boundary as a target Surface, its faces labelled by part."""
    from kneeprep.geometry.morph import Surface
    quads, lab = [], []
    for k, p in enumerate(t.face_parts):
        q = T.face_nodes(t.elements, t.surfaces[p])
        quads.append(q); lab.append(np.full(2 * len(q), k))
    q = np.concatenate(quads)
    f = np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]])
    lab = np.concatenate([np.r_[np.full(len(a), k), np.full(len(a), k)]
                          for k, a in enumerate(quads)])
    return Surface(t.nodes, f), lab


def test_place_sections_reproduces_a_symmetric_template():
    """On the template's own surface (no posterior widening: stations evenly spaced around the
    superior axis) the re-built stations are the template's stations."""
    from kneeprep.geometry.morph import _Projector, _scaled_jacobian, _Topo
    t = T.meniscus_template("m", 16.0, 6.5, 6.0, 1.2, 270.0, 36, 8, 4, (0, 0, 1), 0.15, 0.0)
    tgt, lab = _template_target(t)
    topo = _Topo(t)
    proj = _Projector(topo, tgt, lab, None, False)
    G = MF.meniscus_grid(t)
    X, p2, info = MF.place_sections(t.nodes, G, proj, tgt, axis=(np.zeros(3), [0, 1.0, 0]))
    assert info["stations_placed"] == 35 and info["stations_kept"] == 2
    assert np.abs(X - t.nodes).max() < 0.05  # centroids re-spaced by arc length: ~0.01 mm
    assert _scaled_jacobian(X, t.elements).min() > _scaled_jacobian(t.nodes, t.elements).min() - 0.02
    # placed border nodes are on the target; each station lies in a plane through the axis
    border = np.concatenate([G[0, :, 1:-1].ravel(), G[-1, :, 1:-1].ravel(),
                             G[:, -1, 1:-1].ravel()])
    assert tgt.closest(X[border])[1].max() < 1e-6
    for i in range(1, 36):
        P = X[G[:, :, i].ravel()][:, [0, 2]]
        d = P[np.argmax(np.linalg.norm(P, axis=1))]
        assert np.abs(P[:, 0] * d[1] - P[:, 1] * d[0]).max() < 1e-6 * np.abs(P).max()
    # the re-built nodes moved to groups that slide on the whole target / the placed lines
    assert {"inferior~section", "superior~section", "periphery~section",
            "inner_cut"} <= set(p2.groups)
    moved = np.concatenate([idx for k, (idx, _) in p2.groups.items()])
    assert len(moved) == len(np.unique(moved))  # every node in one group only


def test_horn_taper():
    kw = dict(radius_outer=16.0, width=6.5, height_outer=6.0, height_inner=1.2, arc_deg=270.0,
              n_circ=40, n_radial=8, n_height=4)
    t0 = T.meniscus_template("m", **kw)
    t1 = T.meniscus_template("m", **kw, horn_taper=0.4, horn_taper_fraction=0.25)
    G = MF.meniscus_grid(t0)
    h0 = t0.nodes[G[-1, -1], 1]; h1 = t1.nodes[G[-1, -1], 1]  # outer-wall top height per station
    assert h1[0] == pytest.approx(0.4 * h0[0]) and h1[-1] == pytest.approx(0.4 * h0[-1])
    assert np.allclose(h1[10:31], h0[10:31])  # untouched past 25 % of the arc
    assert np.all(np.diff(h1[:11]) > 0)  # smooth ramp
    assert np.allclose(t1.nodes[G[-1, 0], 1], t0.nodes[G[-1, 0], 1])  # inner edge height kept
    t2 = T.meniscus_template("m", **kw, horn_taper=0.1, horn_taper_fraction=0.25)
    assert t2.nodes[G[-1, -1, 0], 1] == pytest.approx(1.2)  # not below the inner height
    assert t1.params["horn_taper"] == 0.4 and "horn_taper" not in t0.params
    from kneeprep.geometry.quality import hex_quality
    assert hex_quality(t1.nodes, t1.elements)["scaled_jacobian"].min() > 0.5
    for k in ("superior", "inferior", "periphery", "inner_rim", "anterior_horn_end"):
        assert np.array_equal(t1.node_sets[k], t0.node_sets[k])


def test_rung_planes_on_concentric_arcs_are_radial():
    # inner / outer rims on circles r = 8 / 14 about the y axis, sampled unevenly in angle: the
    # re-spaced rungs are the radial half-planes at even angles (they contain y and the radius)
    m = 61
    ang_even = np.linspace(0.2, 4.4, m)
    ang_uneven = 0.2 + 4.2 * np.linspace(0, 1, m) ** 1.7
    def circ(r, a):
        return np.column_stack([r * np.cos(a), np.full_like(a, 1.5), r * np.sin(a)])
    C, N = MF.rung_planes(circ(8.0, ang_uneven), circ(14.0, ang_even), np.array([0, 1.0, 0]))
    # even arc-length spacing of a polyline through points on the circle: chord-even, so the
    # angles are even up to the chord/arc difference of the coarse sampling
    assert np.allclose(C, circ(11.0, ang_even), atol=0.01)
    tang = np.column_stack([-np.sin(ang_even), np.zeros(m), np.cos(ang_even)])
    assert np.allclose(N, tang, atol=0.01)  # normal = circumferential tangent (along the arc)
    assert np.abs(N[:, 1]).max() < 1e-12  # every plane contains the up direction


def test_rung_planes_fan_out_where_the_inner_rim_is_short():
    # a U: semicircle plus straight legs; inner rim 2 mm from the centre, outer at 8 mm: the
    # rungs are evenly spaced on both rims, so in the bend they fan (not converge on the
    # centre), and in the legs they are parallel
    def u_curve(r, n, leg=10.0):
        s = np.linspace(0, 2 * leg + np.pi * r, n)
        pts = []
        for x in s:
            if x < leg:
                pts.append((r, 0.0, leg - x))
            elif x < leg + np.pi * r:
                a = (x - leg) / r
                pts.append((r * np.cos(a), 0.0, -r * np.sin(a)))
            else:
                pts.append((-r, 0.0, x - leg - np.pi * r))
        return np.array(pts)
    m = 41
    I = u_curve(2.0, 400)[np.linspace(0, 399, m).astype(int)]
    O = u_curve(8.0, 400)[np.linspace(0, 399, m).astype(int)]
    C, N = MF.rung_planes(I, O, np.array([0, 1.0, 0]))
    assert np.allclose(C[0], (5.0, 0, 10.0)) and np.allclose(C[-1], (-5.0, 0, 10.0))
    assert np.allclose(N[0], (0, 0, -1.0)) and np.allclose(N[-1], (0, 0, 1.0))
    Ie = MF.even_polyline(I); Oe = MF.even_polyline(O)
    # every plane passes through its inner and outer points
    assert np.abs(((Ie - C) * N).sum(1)).max() < 1e-9
    assert np.abs(((Oe - C) * N).sum(1)).max() < 1e-9
    with pytest.raises(ValueError, match="must both be"):
        MF.rung_planes(I[:5], O, np.array([0, 1.0, 0]))


def test_horn_straight_template_has_straight_legs():
    kw = dict(radius_outer=16.0, width=6.5, height_outer=6.0, height_inner=1.2, arc_deg=180.0,
              n_circ=40, n_radial=8, n_height=4, posterior_widening=0.0)
    hs = 10.0
    t = T.meniscus_template("m", **kw, horn_straight=hs)
    G = MF.meniscus_grid(t)
    r_mid = 16.0 - 3.25
    L = np.pi * r_mid + 2 * hs
    mid = t.nodes[G[0, 4]]  # inferior face, mid-width line (j = 4 of 8), per station
    d = np.linalg.norm(np.diff(mid, axis=0), axis=1)
    assert d.sum() == pytest.approx(L, rel=2e-3)  # arc (chords) plus the two legs
    nleg = int(np.floor(hs / (L / 40)))  # stations k * L / 40 <= hs are in the legs
    assert np.allclose(d[:nleg], L / 40) and np.allclose(d[-nleg:], L / 40)  # even spacing
    # the leg stations are parallel cross-sections
    for i in list(range(nleg + 1)) + list(range(40 - nleg, 41)):
        P = t.nodes[G[:, :, i].ravel()]
        n = np.linalg.svd(P - P.mean(0))[2][-1]
        assert abs(abs(n @ np.array([0, 0, 1.0])) - 1) < 1e-9  # legs run toward the opening
    # fibre axis (axis 3) along the leg in the legs
    e = np.arange(len(t.elements)).reshape(4, 8, 40)
    a3 = t.element_axes[e[:, :, :nleg].ravel(), 2]
    assert np.allclose(np.abs(a3[:, 2]), 1.0)
    from kneeprep.geometry.quality import hex_quality
    q = hex_quality(t.nodes, t.elements)
    assert q["scaled_jacobian"].min() > 0.5 and q["aspect_ratio"].max() < 6
    assert t.params["horn_straight"] == hs
    # without legs: the stored circular template
    t0 = T.meniscus_template("m", **kw)
    assert "horn_straight" not in t0.params
    with pytest.raises(MeshError, match="horn_straight"):
        T.meniscus_template("m", **kw, horn_straight=-1.0)


def test_horn_narrow():
    kw = dict(radius_outer=16.0, width=6.5, height_outer=6.0, height_inner=1.2, arc_deg=270.0,
              n_circ=40, n_radial=8, n_height=4, posterior_widening=0.0)
    t0 = T.meniscus_template("m", **kw)
    t1 = T.meniscus_template("m", **kw, horn_narrow=0.6, horn_taper_fraction=0.25)
    G = MF.meniscus_grid(t0)

    def width(t):  # inner rim to periphery, inferior face, per station
        return np.linalg.norm(t.nodes[G[0, -1]] - t.nodes[G[0, 0]], axis=1)
    w0, w1 = width(t0), width(t1)
    assert w1[0] == pytest.approx(0.6 * w0[0]) and w1[-1] == pytest.approx(0.6 * w0[-1])
    assert np.allclose(w1[10:31], w0[10:31])  # untouched past 25 % of the arc
    assert np.all(np.diff(w1[:11]) > 0)  # smooth ramp
    assert np.allclose(t1.nodes[G[:, -1]], t0.nodes[G[:, -1]])  # periphery kept
    assert np.allclose(t1.nodes[G[-1, :, 0], 1], t0.nodes[G[-1, :, 0], 1])  # heights kept
    assert t1.params["horn_narrow"] == 0.6 and "horn_narrow" not in t0.params
    with pytest.raises(MeshError, match="horn_narrow"):
        T.meniscus_template("m", **kw, horn_narrow=0.0, horn_taper_fraction=0.25)


def test_horn_straight_posterior_leg_length():
    kw = dict(radius_outer=15.0, width=7.0, height_outer=6.0, height_inner=1.2, arc_deg=210.0,
              n_circ=48, n_radial=8, n_height=4, opening_dir=(0.0, 0.0, -1.0))
    t = T.meniscus_template("m", **kw, horn_straight=4.0, horn_straight_posterior=12.0)
    G = MF.meniscus_grid(t)
    mid = t.nodes[G[0, 4]]
    d = np.linalg.norm(np.diff(mid, axis=0), axis=1)
    step = d[0]
    # straight stretch at each end: consecutive sections parallel (same horizontal normal)
    def nrm(i):
        P = t.nodes[G[:, :, i].ravel()]
        return np.linalg.svd(P - P.mean(0))[2][-1]
    par = [abs(nrm(i) @ nrm(i + 1)) > 1 - 1e-12 for i in range(48)]
    n_ant = par.index(False); n_post = par[::-1].index(False)
    # anterior horn (station 0, x > 0) has the short leg, the posterior one the long leg
    assert t.nodes[G[:, :, 0]].mean((0, 1))[0] > 0 > t.nodes[G[:, :, -1]].mean((0, 1))[0]
    assert n_ant == int(4.0 // step) and n_post == int(12.0 // step)
    assert t.params["horn_straight_posterior"] == 12.0
    with pytest.raises(MeshError, match="horn_straight"):
        T.meniscus_template("m", **kw, horn_straight=4.0, horn_straight_posterior=-1.0)

"""Posterior-horn re-placement of meniscus meshes (kneeprep.geometry.meniscus_horn)."""
import numpy as np
import pytest

from kneeprep.geometry.meniscus_horn import (cap_retarget, reparam_horn, reparam_horns,
                                             sample_layer, tutte_grid)

from hexgrid import block, hexes


def test_tutte_grid_reproduces_affine_grid():
    nu, nv = 5, 3
    A = np.array([[1.0, 0.3], [-0.2, 0.8]]); b = np.array([2.0, -1.0])
    a, c = np.meshgrid(np.arange(nu + 1), np.arange(nv + 1), indexing="ij")
    P = np.stack([a, c], -1) @ A.T + b
    Q = tutte_grid(dict(u0=P[0], u1=P[-1], v0=P[:, 0], v1=P[:, -1]), nu, nv)
    assert np.allclose(Q, P, atol=1e-12)


def test_sample_layer_bilinear_exact():
    X, G = block()
    Xl = X[G[1]]  # (nr + 1, nc + 1, 3)
    uv = np.array([[0.0, 0.0], [3.25, 1.5], [12.0, 4.0], [7.9, 0.1]])
    P = sample_layer(Xl, uv)
    assert np.allclose(P[:, 0], uv[:, 0]) and np.allclose(P[:, 2], 0.5 * uv[:, 1])
    assert np.allclose(P[:, 1], 0.25)


def test_reparam_horn_straight_block_even_lines_and_cut_cap():
    X, G = block()
    nh, nr, nc = 2, 4, 12
    K, f = 6, 0.5
    Y, info = reparam_horn(X, G, K, cap_fraction=f, end="posterior", cut=True)
    i0 = nc - K
    # kept station and the stations before it untouched
    keep = G[:, :, :i0 + 1].ravel()
    assert np.array_equal(Y[keep], X[keep])
    # boundary path: inner line 6 mm, cap 2 mm, outer 6 mm; tip = the farthest point from the
    # kept station's centroid (x 6, z 1): both cap corners are at the same distance, the first
    # (inner corner, s = 6) is taken; cap = f x width 2 mm = 1 mm centred on it
    assert info["path_mm"] == pytest.approx(14.0)
    assert info["tip_s"] == pytest.approx(6.0)
    assert info["cap_mm"] == pytest.approx(1.0)
    s_a = info["inner_mm"]; assert s_a == pytest.approx(5.5)
    t = np.arange(K + 1) / K
    for k in range(nh + 1):
        inner = Y[G[k, 0, i0:]]
        assert np.allclose(inner[:, 0], 6.0 + s_a * t) and np.allclose(inner[:, 2], 0.0)
        assert np.allclose(inner[:, 1], 0.25 * k)
    # the outer line runs back from its end at the kept station to s_b = 6.5 (the cap edge at
    # x = 12, z = 0.5): its stations evenly by arc length along the periphery + cap
    sb = s_a + info["cap_mm"]
    assert info["outer_mm"] == pytest.approx(14.0 - sb)
    # the cap is the straight chord between (12, 0) - 0.5 mm along the inner line and 0.5 mm
    # up the old cap: x = 11.5 .. 12, z = 0 .. 0.5
    cap = Y[G[0, :, nc]]
    assert np.allclose(cap[0, [0, 2]], [11.5, 0.0]) and np.allclose(cap[-1, [0, 2]], [12.0, 0.5])
    d = np.diff(cap, axis=0)
    assert np.allclose(d, d[0])  # even along the chord
    # every node stays inside the old block, elements stay right-handed
    assert (Y[:, 0] <= 12 + 1e-12).all() and (Y[:, 2] >= -1e-12).all() and (Y[:, 2] <= 2 + 1e-12).all()
    from kneeprep.geometry.morph import _scaled_jacobian
    assert _scaled_jacobian(X, hexes(G)).min() == pytest.approx(1.0)
    assert _scaled_jacobian(Y, hexes(G)).min() > 0


def test_reparam_horn_anterior_is_mirror_of_posterior():
    X, G = block()
    Y, _ = reparam_horn(X, G, 5, 0.4, end="posterior", cut=True)
    Xm = X.copy(); Xm[:, 0] = 12.0 - Xm[:, 0]
    Gm = G[:, :, ::-1]  # station order reversed: the same block seen from the other end
    Ym, _ = reparam_horn(Xm, Gm, 5, 0.4, end="anterior", cut=True)
    Ym[:, 0] = 12.0 - Ym[:, 0]
    assert np.allclose(Ym, Y, atol=1e-12)


def test_reparam_horn_uncut_cap_follows_path():
    X, G = block()
    Y, info = reparam_horn(X, G, 6, cap_fraction=0.5, end="posterior", cut=False)
    cap = Y[G[1, :, 12]]
    # cap from s 5.5 (inner line, x 11.5) to 6.5 (old cap, z 0.5): through the corner (12, 0)
    assert np.allclose(cap[0, [0, 2]], [11.5, 0.0]) and np.allclose(cap[-1, [0, 2]], [12.0, 0.5])
    assert np.allclose(cap[2, [0, 2]], [12.0, 0.0])


def test_reparam_horns_guard_and_bad_input():
    from kneeprep.geometry.templates import load_template
    t = load_template("medial_meniscus")
    X = t.nodes.copy()
    # the template's own horn has no element below 0.5: nothing to gain, left as it is
    Y, info = reparam_horns(X, t, (0, 8), 0.4, min_gain=0.5)
    assert info["ends_moved"] == [] and np.array_equal(Y, X)
    assert info["posterior"]["below_0_5_before"] == 0 and not info["posterior"]["kept"]
    Y, info = reparam_horns(X, t, (0, 8), 0.4, min_gain=None)
    assert info["ends_moved"] == ["posterior"] and not np.array_equal(Y, X)
    assert info["posterior"]["sj_after"] > 0
    with pytest.raises(ValueError):
        reparam_horns(X, t, (0, 8), 0.4, min_gain=1.5)
    Xb, G = block()
    for kw in (dict(n_stations=0), dict(n_stations=12), dict(n_stations=4, cap_fraction=0.0),
               dict(n_stations=4, end="middle")):
        with pytest.raises(ValueError):
            reparam_horn(Xb, G, **kw)


def test_cap_retarget_slides_on_own_cap():
    X, G = block()
    Y, _ = reparam_horn(X, G, 6, 0.5, "posterior", cut=True)

    class P:
        groups = {"posterior_horn_end": (np.array([G[1, 2, 12]]), None),
                  "posterior_horn_end+superior": (np.array([G[2, 2, 12]]), None),
                  "superior": (np.array([G[2, 2, 5]]), "keep")}
    pr = cap_retarget(Y, G, P(), ["posterior"])
    assert pr.groups["superior"][1] == "keep"
    q = np.array([[13.0, 0.2, 0.2]])  # beyond the cut cap
    c = pr.groups["posterior_horn_end"][1](q)[0][0]
    # on the cap plane through (11.5, *, 0) and (12, *, 0.5): x - z = 11.5
    assert c[0] - c[2] == pytest.approx(11.5, abs=1e-9)
    e = pr.groups["posterior_horn_end+superior"][1](q)[0][0]
    assert e[1] == pytest.approx(0.5) and e[0] - e[2] == pytest.approx(11.5, abs=1e-9)


def test_reparam_horn_axis_cap_runs_across_the_horn():
    X, G = block()
    # kept station 6 (centroid x 6, z 1); the tip = the first farthest point of B, the inner
    # cap corner (12, 0): axis ~ (6, 0, -1) / |.|.  Cut depth cap_fraction x width / 2 = 0.5 mm
    Y, info = reparam_horn(X, G, 6, cap_fraction=0.5, end="posterior", cut=True, cap_mode="axis")
    ax = np.array([6.0, 0.0, -1.0]); ax /= np.linalg.norm(ax)
    cap = Y[G[1, :, 12]]
    c0 = np.array([6.0, 0.25, 1.0])
    t = (cap - c0) @ ax
    t_tip = (np.array([12.0, 0.25, 0.0]) - c0) @ ax
    # both cap corners at the cut depth (within the 4001-point search resolution)
    assert t[0] == pytest.approx(t_tip - 0.5, abs=0.01) and t[-1] == pytest.approx(t_tip - 0.5, abs=0.01)
    with pytest.raises(ValueError):
        reparam_horn(X, G, 6, 0.5, cap_mode="round")


def test_reparam_horn_upright_removes_lean_along_the_horn():
    X, G = block()
    X[:, 0] += 2.0 * X[:, 1]  # every column leans along the block: 0.5 mm over its 0.25 mm
    K = 6
    Y, _ = reparam_horn(X, G, K, cap_fraction=0.5, end="posterior", cut=True, upright=2,
                        up=(0.0, 1.0, 0.0))
    nc = 12
    lean = Y[G[-1]] - Y[G[0]]  # (nr + 1, nc + 1, 3) top - bottom
    # stations up to the kept one keep their lean; from 2 past it on the columns are upright
    # along the horn (x), ramping in between (w = 1/2 at the first re-placed station)
    assert np.allclose(lean[:, :nc - K + 1, 0], 1.0)
    assert np.allclose(lean[:, nc - K + 1, 0], 0.5, atol=1e-9)
    assert np.allclose(lean[:, nc - K + 2:, 0], 0.0, atol=1e-9)
    # heights unchanged
    assert np.allclose(lean[..., 1], 0.5)


def test_reparam_horns_min_poor():
    from kneeprep.geometry.templates import load_template
    t = load_template("medial_meniscus")
    X = t.nodes.copy()
    _, info = reparam_horns(X, t, (0, 8), 0.4, min_gain=None, min_poor=0.25)
    assert info["ends_moved"] == []  # no poor element in the template's horn: not tried
    with pytest.raises(ValueError):
        reparam_horns(X, t, (0, 8), 0.4, min_poor=2.0)


@pytest.mark.slow
def test_morph_hook_on_lenhart2015_medial():
    """The MeshParams hook end to end on the fanned lenhart2015 medial horn (docs/meshing.md)."""
    import warnings
    from pathlib import Path
    from kneeprep.geometry.mesh_params import MeshParams
    from kneeprep.geometry.mesh_stage import _read_stl
    from kneeprep.geometry.morph import morph_template
    from kneeprep.geometry.templates import load_template
    tgt = _read_stl(Path(__file__).parent / "data/meshing/lenhart2015/medial_meniscus.stl")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = morph_template(load_template("medial_meniscus"), tgt, None,
                           MeshParams(frame="opensim"), "medial_meniscus")
    h = r.report["meniscus_horn"]
    # both horns are fanned (inner rim 0.28 / 0.46 x the periphery over the re-placed stations)
    # and a cap across the tip is tried on each; an end is kept only where it gains (session 6:
    # both kept; session 7, with the cut caps bulged toward the tip, the anterior try lowers
    # the horn's min SJ 0.246 -> 0.179 with no fewer elements below 0.5 and is dropped)
    for end in ("anterior", "posterior"):
        e = h[end]
        assert e["cap_mode"] == "axis" and e["fan_ratio"] < 0.5
        gained = e["below_0_5_after"] <= 0.9 * e["below_0_5_before"] and e["sj_after"] > 0
        assert e["kept"] == gained and (end in h["ends_moved"]) == gained
    assert h["ends_moved"] == ["posterior"]
    assert h["posterior"]["below_0_5_after"] <= 0.5 * h["posterior"]["below_0_5_before"]
    q = r.report["quality"]
    assert q["n_inverted"] == 0
    # every issue-3 target met since session 7 (min SJ 0.264, AR 15.6 with the horn step off;
    # max 0.59 mm in session 6): docs/meshing.md
    assert all(r.report["checks"].values()), r.report["checks"]


def test_reparam_horn_keep_evens_stations_and_keeps_cap():
    """cap_mode 'keep' (S6-H4): stations crowded toward the kept one are spread evenly along
    the inner rim and periphery; the cap and the kept stations stay where they were."""
    X, G = block()
    nc, K = 12, 6
    i0 = nc - K
    # move the stations beyond the kept one: x = 6 + 6 (u / 6)^2 (crowded at the kept end)
    u = X[:, 0] - i0
    m = u > 0
    X[m, 0] = i0 + K * (u[m] / K) ** 2
    Y, info = reparam_horn(X, G, K, cap_mode="keep")
    assert info["cap_mode"] == "keep" and info["cap_depth_mm"] is None
    assert np.array_equal(Y[G[:, :, :i0 + 1].ravel()], X[G[:, :, :i0 + 1].ravel()])
    assert np.allclose(Y[G[:, :, nc].ravel()], X[G[:, :, nc].ravel()], atol=1e-12)  # the cap
    # inner rim and periphery: stations now 1 mm apart (even arc length on straight lines);
    # the lines between follow the Tutte parameters (monotone along the horn)
    for k in range(3):
        for j in (0, 4):
            assert np.allclose(Y[G[k, j, i0:], 0], np.arange(i0, nc + 1), atol=1e-9)
        for j in (1, 2, 3):
            assert (np.diff(Y[G[k, j, i0:], 0]) > 0.3).all()
    assert info["fan_ratio"] == pytest.approx(1.0)  # inner rim as long as the periphery


def _sector(r_in=2.0, r_out=10.0, nc=12, nr=4, nh=2, deg=90.0, dy=0.5):
    """Annular-sector block: station i at angle i deg / nc, radial j from r_in to r_out."""
    G = np.arange((nh + 1) * (nr + 1) * (nc + 1)).reshape(nh + 1, nr + 1, nc + 1)
    k, j, i = np.meshgrid(np.arange(nh + 1), np.arange(nr + 1), np.arange(nc + 1), indexing="ij")
    a = np.radians(deg) * i / nc; r = r_in + (r_out - r_in) * j / nr
    X = np.zeros((G.size, 3))
    X[G.ravel(), 0] = (r * np.cos(a)).ravel(); X[G.ravel(), 2] = (r * np.sin(a)).ravel()
    X[G.ravel(), 1] = (k * dy).ravel()
    return X, G


def test_reparam_horn_auto_cuts_a_fanned_horn_only():
    from kneeprep.geometry import meniscus_horn as H
    # sector: inner / outer arc length = r_in / r_out over any stations
    X, G = _sector(r_in=2.0, r_out=10.0)
    _, info = reparam_horn(X, G, 6, 0.4, cut=True, cap_mode="auto")
    assert info["fan_ratio"] == pytest.approx(0.2, rel=1e-9)
    assert info["cap_mode"] == "axis" and info["cap_depth_mm"] is not None
    X2, G2 = _sector(r_in=8.0, r_out=10.0)
    Y2, info2 = reparam_horn(X2, G2, 6, 0.4, cut=True, cap_mode="auto")
    assert info2["fan_ratio"] == pytest.approx(0.8, rel=1e-9) and info2["cap_mode"] == "keep"
    # a sector with even stations is its own even re-spacing (arc length = angle): unchanged
    assert np.allclose(Y2, X2, atol=1e-9)
    assert 0.2 < H.FAN_RATIO < 0.8


def test_reparam_horns_auto_keep_stations_and_flat_retry():
    from kneeprep.geometry.templates import load_template
    t = load_template("lateral_meniscus")
    X = t.nodes.copy()
    nc = t.params["n_circ"]
    # crowd the last 16 stations toward the kept one (a template horn is not fanned: "keep")
    from kneeprep.geometry.meniscus_fit import meniscus_grid
    G = meniscus_grid(t)
    i0 = nc - 16
    Y = X.copy()
    for i in range(i0 + 1, nc):
        w = ((i - i0) / 16) ** 2 * 16 + i0  # new fractional station
        a = int(np.floor(w)); f = w - a
        Y[G[:, :, i].ravel()] = (1 - f) * X[G[:, :, a].ravel()] + f * X[G[:, :, a + 1].ravel()]
    Z, info = reparam_horns(Y, t, (0, 8), 0.4, min_gain=None, cap_mode="auto",
                            keep_stations=(0, 16), upright=3, retry_flat=True)
    p = info["posterior"]
    assert p["cap_mode"] == "keep" and p["kept"] and info["ends_moved"] == ["posterior"]
    # the 16 stations re-spaced along the inner rim: the crowding toward the kept station
    # undone and the gaps graded geometrically toward the cap, the last HORN_GRADE_KEEP x the
    # first (session 7; 1 = even, the session-6 layout)
    from kneeprep.geometry.meniscus_horn import HORN_GRADE_KEEP
    mid = Z[G[2, 0, i0:]]
    sp = np.linalg.norm(np.diff(mid, axis=0), axis=1)
    sp0 = np.linalg.norm(np.diff(Y[G[2, 0, i0:]], axis=0), axis=1)
    assert sp0[-1] / sp0[0] > 1.3  # the input: gaps growing toward the tip
    assert np.all(np.diff(sp) < 0)  # now shrinking toward the tip
    assert sp[-1] / sp[0] == pytest.approx(HORN_GRADE_KEEP, abs=0.05)
    assert p["sj_after"] > 0 and p["upright"] in (0, 3)


def test_onto_layer_along_hits_a_sloping_face():
    from kneeprep.geometry.meniscus_horn import _onto_layer_along
    # layer on the plane y = 0.3 x + 0.1 z (a 6 x 4 grid over x 0..6, z 0..4)
    x, z = np.meshgrid(np.arange(7.0), np.arange(5.0))
    Xl = np.stack([x, 0.3 * x + 0.1 * z, z], -1)  # (5, 7, 3): [v, u]
    P = np.array([[2.5, 3.0, 1.5], [4.2, -1.0, 3.3], [9.0, 0.0, 1.0]])
    Q = _onto_layer_along(Xl, P, (0.0, 1.0, 0.0))
    # moved straight along y onto the plane (above or below it); the last point's vertical
    # line misses the layer (x = 9 > 6): unchanged
    assert np.allclose(Q[:2, [0, 2]], P[:2, [0, 2]])
    assert np.allclose(Q[:2, 1], 0.3 * P[:2, 0] + 0.1 * P[:2, 2])
    assert np.array_equal(Q[2], P[2])


def test_reparam_horn_keep_upright_top_nodes_stay_on_a_sloping_top():
    from kneeprep.geometry import meniscus_horn as H
    X, G = block()
    X[:, 1] += 0.2 * X[:, 2]  # top and bottom slope across the horn (z)
    X[:, 0] += 2.0 * (X[:, 1] - 0.2 * X[:, 2])  # columns lean along the horn
    X[:, 1] += 0.1 * X[:, 0]  # ... and the faces slope along it: y = 0.1 x + 0.2 z + k dy
    old = H.UPRIGHT_ON_FACES
    try:
        H.UPRIGHT_ON_FACES = True
        Y, _ = reparam_horn(X, G, 6, cap_mode="keep", upright=2, up=(0.0, 1.0, 0.0))
        H.UPRIGHT_ON_FACES = False
        Y0, _ = reparam_horn(X, G, 6, cap_mode="keep", upright=2, up=(0.0, 1.0, 0.0))
    finally:
        H.UPRIGHT_ON_FACES = old
    top = Y[G[2, :, 8:11]].reshape(-1, 3)  # re-placed stations past the ramp (not the cap)
    # on the old top plane (the top layer's bilinear surface is that plane): y = 0.1 x + 0.2 z + 0.5
    off = top[:, 1] - (0.1 * top[:, 0] + 0.2 * top[:, 2] + 0.5)
    assert np.abs(off).max() < 1e-9
    top0 = Y0[G[2, :, 8:11]].reshape(-1, 3)  # without: shifted along x, off the sloping plane
    assert np.abs(top0[:, 1] - (0.1 * top0[:, 0] + 0.2 * top0[:, 2] + 0.5)).max() > 0.02


def test_reparam_horn_keep_upright_scale_takes_out_that_fraction_of_the_lean():
    """UPRIGHT_KEEP_SCALE (S6-H7, developer switch, 1 = off): in cap mode "keep" the columns
    keep (1 - scale) of their lean past the ramp; cut caps ("axis") are not affected."""
    from kneeprep.geometry import meniscus_horn as H
    X, G = block()
    X[:, 0] += 2.0 * X[:, 1]  # every column leans 0.5 mm along the block over its 0.5 mm height
    K = 6; nc = 12
    old = H.UPRIGHT_KEEP_SCALE
    try:
        out = {}
        for sc in (1.0, 0.4, 0.0):
            H.UPRIGHT_KEEP_SCALE = sc
            out[sc] = [reparam_horn(X, G, K, cap_mode=m, upright=2, up=(0.0, 1.0, 0.0))[0]
                       for m in ("keep", "axis")]
    finally:
        H.UPRIGHT_KEEP_SCALE = old
    for sc, (Yk, Ya) in out.items():
        lean = Yk[G[-1]] - Yk[G[0]]
        assert np.allclose(lean[:, :nc - K + 1, 0], 1.0)  # kept stations untouched
        assert np.allclose(lean[:, nc - K + 1, 0], 1.0 - 0.5 * sc, atol=1e-9)  # ramp w = 1/2
        assert np.allclose(lean[:, nc - K + 2:, 0], 1.0 - sc, atol=1e-9)
        assert np.allclose(lean[..., 1], 0.5)
        np.testing.assert_array_equal(Ya, out[1.0][1])  # the cut cap: unchanged
    # scale 0 is the flat layout
    Y0, _ = reparam_horn(X, G, K, cap_mode="keep", upright=0)
    np.testing.assert_allclose(out[0.0][0], Y0, atol=1e-12)


# ---------------------------------------------------------------- S7-H1: grading, bulge, extension
def test_station_fractions_geometric():
    from kneeprep.geometry.meniscus_horn import station_fractions
    assert np.array_equal(station_fractions(6), np.arange(7) / 6)
    t = station_fractions(6, 0.4)
    g = np.diff(t)
    assert t[0] == 0 and t[-1] == pytest.approx(1.0)
    assert g[-1] / g[0] == pytest.approx(0.4)
    assert np.allclose(g[1:] / g[:-1], 0.4 ** 0.2)  # constant ratio between gaps
    with pytest.raises(ValueError):
        station_fractions(0)


def test_grade_for_last_gap():
    from kneeprep.geometry.meniscus_horn import grade_for_last_gap, station_fractions
    g = grade_for_last_gap(10, 14.0, 0.5)
    assert 0 < g < 1
    t = station_fractions(10, g) * 14.0
    assert t[-1] - t[-2] == pytest.approx(0.5, abs=1e-9)
    assert grade_for_last_gap(10, 14.0, 1.4) == 1.0  # even spacing is already that short
    with pytest.raises(ValueError):
        grade_for_last_gap(10, -1.0, 0.5)


def test_reparam_horn_keep_graded_stations():
    """keep mode with grade 0.5 on a straight block: the inner rim and periphery stations at
    the fractions of station_fractions (1 mm apart on average), the cap where it was."""
    from kneeprep.geometry.meniscus_horn import station_fractions
    X, G = block()
    nc, K = 12, 6
    i0 = nc - K
    Y, info = reparam_horn(X, G, K, cap_mode="keep", grade=0.5)
    t = station_fractions(K, 0.5)
    for k in range(3):
        for j in (0, 4):
            assert np.allclose(Y[G[k, j, i0:], 0], i0 + K * t, atol=1e-9)
    assert np.allclose(Y[G[:, :, nc].ravel()], X[G[:, :, nc].ravel()], atol=1e-12)
    with pytest.raises(ValueError):
        reparam_horn(X, G, K, cap_mode="keep", grade=0.0)


def test_reparam_horn_last_gap_matches_cap_spacing():
    X, G = block()
    nc, K, nr = 12, 6, 4
    Y, info = reparam_horn(X, G, K, cap_fraction=0.5, cut=True, last_gap=0.5)
    # cap 1 mm wide (test above) / 4 radial gaps -> 0.25 mm; last gap 0.5 x 0.25 mm, but the
    # grade is not taken below HORN_GRADE_MIN (0.3): the inner line (5.5 mm) gets that grade
    from kneeprep.geometry.meniscus_horn import HORN_GRADE_MIN, station_fractions
    inner = Y[G[0, 0, nc - K:], 0]
    assert np.allclose(inner, 6.0 + info["inner_mm"] * station_fractions(K, HORN_GRADE_MIN))
    Y2, info2 = reparam_horn(X, G, K, cap_fraction=0.5, cut=True, last_gap=3.0)
    inner2 = Y2[G[0, 0, nc - K:], 0]
    assert inner2[-1] - inner2[-2] == pytest.approx(3.0 * info2["cap_mm"] / nr, abs=1e-6)


def test_reparam_horn_bulge_moves_cap_middle_toward_the_path():
    """Straight block, cap centred on the corner (12, 0) (cap_mode path): the chord runs from
    (11.5, 0) to (12, 0.5), the path through the corner; bulge b puts the cap's middle node
    at (1 - b) x the chord's middle + b x the corner (the block is affine in (u, v))."""
    X, G = block()
    for b in (0.0, 0.5):
        Y, _ = reparam_horn(X, G, 6, cap_fraction=0.5, cut=True, bulge=b)
        mid = Y[G[1, 2, 12]][[0, 2]]
        assert np.allclose(mid, (1 - b) * np.array([11.75, 0.25]) + b * np.array([12.0, 0.0]))
        cap = Y[G[1, :, 12]]
        assert np.allclose(cap[0, [0, 2]], [11.5, 0.0]) and np.allclose(cap[-1, [0, 2]], [12.0, 0.5])
    with pytest.raises(ValueError):
        reparam_horn(X, G, 6, cap_fraction=0.5, cut=True, bulge=1.0)


def test_extend_to_tip_carries_cap_to_target_end():
    """Straight block x 0..12 inside a box target x -1..14: the cap's inner nodes are 2 mm
    short of the target's end along the horn; fraction 0.5 moves the cap 1 mm, the ramp
    stations by m / n_ramp of that, the others not at all."""
    import types
    import trimesh
    from kneeprep.geometry.meniscus_horn import extend_to_tip
    X, G = block()  # x 0..12, y 0..0.5, z 0..2
    box = trimesh.creation.box(extents=[15.0, 1.5, 3.0])
    box.apply_translation([6.5, 0.25, 1.0])
    tgt = types.SimpleNamespace(v=box.vertices, f=box.faces)
    Y, info = extend_to_tip(X, G, "posterior", tgt, n_ramp=4, fraction=0.5)
    assert info["reach_mm"] == pytest.approx(2.0) and info["moved_mm"] == pytest.approx(1.0)
    assert info["n_inside"] == 3  # layers 1..nh-1 (1) x radial 1..nr-1 (3)
    d = Y - X
    assert np.allclose(d[:, 1:], 0)
    for i in range(13):
        want = 0.0 if i <= 8 else (i - 8) / 4 * 1.0
        assert np.allclose(d[G[:, :, i].ravel(), 0], want)
    # anterior end: the same toward -x (the target's end is 1 mm beyond station 0)
    Ya, ia = extend_to_tip(X, G, "anterior", tgt, n_ramp=4, fraction=1.0)
    assert ia["reach_mm"] == pytest.approx(1.0)
    assert np.allclose(Ya[G[:, :, 0].ravel(), 0], -1.0)
    with pytest.raises(ValueError):
        extend_to_tip(X, G, "middle", tgt)

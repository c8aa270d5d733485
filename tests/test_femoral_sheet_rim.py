"""Tests of the open femoral sheet's rim helpers (session 7): the rim correspondence's gap cap
(kneeprep.geometry.param2d.cap_gaps), the trim's thin spots inside the sheet given back
(morph._restore_inner_spots) and the thin rim peeled (morph._peel_thin_rim)."""
import numpy as np
import pytest

from kneeprep.geometry import morph as M
from kneeprep.geometry import param2d as P


def _gaps(s):
    lift = np.unwrap(2 * np.pi * np.asarray(s)) / (2 * np.pi)
    return np.diff(np.r_[lift, lift[0] + 1.0])


def test_cap_gaps_limits_every_gap_and_keeps_the_rest_in_proportion():
    k = 20
    # one stretched stretch: 4 gaps of 3 mean gaps, the other 16 share the rest evenly
    g = np.r_[np.full(4, 3.0 / k), np.full(16, (1 - 12.0 / k) / 16)]
    s = (0.3 + np.r_[0.0, np.cumsum(g)[:-1]]) % 1.0
    out = P.cap_gaps(s, 1.5)
    go = _gaps(out)
    assert go.sum() == pytest.approx(1.0)
    assert (go > 0).all()
    assert go.max() <= 1.5 / k * (1 + 1e-9)
    # the capped gaps are exactly at the cap; the excess (4 x 1.5 / k) is shared by the
    # others in proportion to their length: equal gaps stay equal
    assert np.allclose(go[:4], 1.5 / k)
    assert np.allclose(go[4:], (1 - 6.0 / k) / 16)
    # the mean parameter is kept (lifted)
    lift_in = np.unwrap(2 * np.pi * s) / (2 * np.pi)
    lift_out = np.unwrap(2 * np.pi * out) / (2 * np.pi)
    d = lift_out.mean() - lift_in.mean()
    assert abs(d - round(d)) < 1e-12


def test_cap_gaps_leaves_gaps_under_the_cap_alone_and_refuses_a_cap_of_one():
    rng = np.random.default_rng(0)
    g = 1.0 + 0.2 * rng.random(30); g /= g.sum()
    s = np.r_[0.0, np.cumsum(g)[:-1]]
    assert np.allclose(P.cap_gaps(s, 1.5), s)
    assert P.cap_gaps(s, 0.0) is s
    with pytest.raises(ValueError):
        P.cap_gaps(s, 1.0)
    with pytest.raises(ValueError):
        P.cap_gaps(s[::-1], 1.5)  # not in cyclic order


def test_cap_gaps_keeps_the_cyclic_order_of_a_random_correspondence():
    rng = np.random.default_rng(3)
    g = rng.random(50) ** 4 + 1e-4; g /= g.sum()
    s = (0.77 + np.r_[0.0, np.cumsum(g)[:-1]]) % 1.0
    out = P.cap_gaps(s, 1.3)
    go = _gaps(out)
    assert (go > 0).all() and go.sum() == pytest.approx(1.0)
    assert go.max() <= 1.3 / 50 * (1 + 1e-9)


def test_rim_correspondence_gap_cap_evens_a_stretched_side():
    # template rim: a circle; target loop: the same circle, but the template's registered rim
    # has no points near one quarter of it (the anchors skip it), so that quarter gets few rim
    # points; the cap gives it its share
    n = 40
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    rim_ref = np.column_stack([np.cos(a), np.sin(a), np.zeros(n)]) * 10
    squeezed = a * 0.75  # registered rim: 3 / 4 of the circle
    rim = np.column_stack([np.cos(squeezed), np.sin(squeezed), np.zeros(n)]) * 10
    b = np.linspace(0, 2 * np.pi, 400, endpoint=False)
    loop = np.column_stack([np.cos(b), np.sin(b), np.zeros(400)]) * 10
    s0, _ = P.rim_correspondence(rim, loop, rim_ref=rim_ref)
    s1, _ = P.rim_correspondence(rim, loop, rim_ref=rim_ref, gap_cap=1.3)
    g0, g1 = np.abs(_gaps(s0)), np.abs(_gaps(s1))
    assert g0.max() > 5 / n            # the stretched quarter: one gap over a quarter circle
    assert g1.max() <= 1.3 / n * (1 + 1e-6)
    assert np.sort(np.abs(_gaps(s1))).sum() == pytest.approx(1.0)


def _grid_sheet(n=20, size=20.0):
    u = np.linspace(0, size, n + 1)
    U, V = np.meshgrid(u, u)
    v = np.column_stack([U.ravel(), V.ravel(), np.zeros(U.size)])
    i = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    f = np.concatenate([np.stack([i[:-1, :-1], i[:-1, 1:], i[1:, 1:]], -1).reshape(-1, 3),
                        np.stack([i[:-1, :-1], i[1:, 1:], i[1:, :-1]], -1).reshape(-1, 3)])
    return M.Surface(v, f)


def test_restore_inner_spots_gives_back_a_hole_but_not_the_rim_sliver():
    s = _grid_sheet()
    c = s.centroid
    inner = np.linalg.norm(c[:, :2] - 10.0, axis=1) < 3.0     # a thin spot inside
    rim = c[:, 0] < 2.0                                        # a thin sliver at the rim
    keep = ~inner & ~rim
    out = M._restore_inner_spots(s, keep)
    assert out[inner].all()
    assert not out[rim].any()
    assert (out[keep]).all()
    assert M._restore_inner_spots(s, np.ones(len(s.f), bool)).all()


def test_peel_thin_rim_leaves_no_thin_boundary_vertex():
    s = _grid_sheet()
    # thickness grows linearly from 0.2 mm at x = 0 to 2.2 mm at x = 20
    th_v = 0.2 + 0.1 * s.v[:, 0]
    keep = np.ones(len(s.f), bool)
    out = M._peel_thin_rim(s, keep, th_v, 0.6)
    kept = M.Surface(s.v, s.f[out])
    bv = np.unique(kept.boundary_edges())
    assert (th_v[bv] >= 0.6).all()
    # only the strip thinner than 0.6 mm (x < 4 mm) is taken away: vertices at x >= 4 stay
    assert kept.centroid[:, 0].min() > 4.0 - 1e-9
    assert kept.centroid[:, 0].min() < 5.0
    assert (kept.centroid[:, 0] > 4.0).sum() == len(s.f) - (s.centroid[:, 0] < 4.0).sum()


def test_smooth_rim_faces_fills_notches_drops_ears_and_adds_no_vertex():
    s = _grid_sheet()
    c = s.centroid
    keep = c[:, 0] > 5.0
    # a jagged boundary: the x 5-6 mm column of faces kept in every other row (ears), and a
    # notch: one face of the x 6-7 mm column taken out
    col = (c[:, 0] > 4.0) & (c[:, 0] < 5.0)
    keep |= col & (np.floor(c[:, 1]).astype(int) % 2 == 0)
    notch = np.flatnonzero((c[:, 0] > 5.0) & (c[:, 0] < 6.0) & (c[:, 1] > 10) & (c[:, 1] < 11))
    keep[notch[0]] = False
    out = M._smooth_rim_faces(s, keep)
    assert out[notch[0]]                                    # the notch filled
    vk = np.unique(s.f[keep]); vo = np.unique(s.f[out])
    assert np.isin(vo, vk).all()                            # no new vertex
    kept = M.Surface(s.v, s.f[out])
    # no ear left: every kept face has at least two kept neighbours
    _, fa, fb = M._face_edges(kept.f)
    nb = np.bincount(np.r_[fa, fb], minlength=len(kept.f))
    assert (nb >= 2).all()
    # a straight boundary is left alone but for the ears at the rectangle's corners
    straight = c[:, 0] > 5.0
    diff = np.flatnonzero(M._smooth_rim_faces(s, straight) != straight)
    corners = np.array([[5.0, 0.0], [20.0, 0.0], [5.0, 20.0], [20.0, 20.0]])
    near = np.min(np.linalg.norm(c[diff, None, :2] - corners[None], axis=2), axis=1)
    assert len(diff) <= 4 and (near < 1.0).all()


def test_graph_depth_of_a_grid_from_its_boundary():
    n = 6
    i = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    e = np.concatenate([np.column_stack([i[:, :-1].ravel(), i[:, 1:].ravel()]),
                        np.column_stack([i[:-1, :].ravel(), i[1:, :].ravel()])])
    rim = np.unique(np.r_[i[0], i[-1], i[:, 0], i[:, -1]])
    d = P.graph_depth(e, (n + 1) ** 2, rim)
    r, cidx = np.divmod(np.arange((n + 1) ** 2), n + 1)
    want = np.minimum(np.minimum(r, n - r), np.minimum(cidx, n - cidx))
    assert (d == want).all()


def test_metric_relax_rim_band_weight_pulls_the_first_row_to_the_rim():
    # a square sheet (identity metric) and a quad grid in the same disk map: weighting the
    # edges next to the rim 4 x moves the first row of free nodes toward the rim; weights of
    # 1 give the plain solve; bad weights are refused
    v, f = _grid_sheet(10, 10.0).v, _grid_sheet(10, 10.0).f
    loop = P.boundary_loop(f, v)
    uv_t = P.disk_map(v, f, loop, P._cum_length(v[loop]))
    m = 8
    w = np.linspace(0.5, 9.5, m + 1)
    A, B = np.meshgrid(w, w)
    X = np.column_stack([A.ravel(), B.ravel(), np.zeros(A.size)])
    i = np.arange((m + 1) ** 2).reshape(m + 1, m + 1)
    q = np.stack([i[:-1, :-1], i[:-1, 1:], i[1:, 1:], i[1:, :-1]], -1).reshape(-1, 4)
    rim = P.boundary_loop(q, X)
    tri = np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]])
    uv_q = P.disk_map(X, tri, rim, P._cum_length(X[rim]))
    e = np.unique(np.sort(np.concatenate([q[:, [k, (k + 1) % 4]] for k in range(4)]), axis=1),
                  axis=0)
    fixed = np.zeros(len(X), bool); fixed[rim] = True
    d = P.graph_depth(e, len(X), rim)
    near = np.minimum(d[e[:, 0]], d[e[:, 1]]) < 1
    plain = P.metric_relax(uv_t, v, f, uv_q, e, fixed, 2)
    ones = P.metric_relax(uv_t, v, f, uv_q, e, fixed, 2, edge_w=np.ones(len(e)))
    assert np.allclose(plain, ones)
    heavy = P.metric_relax(uv_t, v, f, uv_q, e, fixed, 2, edge_w=np.where(near, 4.0, 1.0))
    row1 = d == 1
    # distance in the disk from each first-row node to the nearest rim node
    def gap(uv):
        return np.min(np.linalg.norm(uv[row1][:, None] - uv[rim][None], axis=2), axis=1)
    assert (gap(heavy) < gap(plain) - 1e-6).all()
    with pytest.raises(ValueError):
        P.metric_relax(uv_t, v, f, uv_q, e, fixed, 1, edge_w=np.zeros(len(e)))

"""Rim lines of closed plate targets followed by arc length (issue 3, session 4).

The articular (or deep) rim line of a label-map cartilage plate is the boundary between the
faces labelled articular and side: ragged (the labels zigzag along the rounded edge), with lobes
(a curled lateral edge, a narrow tip) and sometimes a detour into a crack or round a pinched
hole.  Rim nodes slid along it by closest-point projection and chain smoothing in 3D cut
straight across the lobes (the chain shortens).  Here the line is turned into one clean closed
curve and the template's rim nodes are placed on it by a correspondence that keeps their cyclic
order and spaces them by arc length, so a lobe wider than the neck width gets its share of rim
nodes:

1. :func:`rim_loop_points`: the rim edges' longest closed walk (an Euler circuit of the edge
   set's largest component: a boundary of a face set on a closed surface has even degree at
   every vertex), resampled at a fine spacing; necks cut: where the curve comes back within
   ``neck`` mm of itself after more than ``NECK_ARC`` x ``neck`` mm of arc (a crack, a pinched
   hole, a lobe narrower than ``neck``), the shorter arc is dropped; the zigzag smoothed by a
   Gaussian of width ``sigma`` mm in arc length; points put back on the target.
2. :class:`RimLoop`: the curve with its arc-length parameter; ``closest`` has the
   :class:`kneeprep.geometry.morph.Polyline` interface, so it is the rim projector later on.
3. :func:`place_on_loop`: loop parameters of the ordered rim nodes (anchors that keep the cyclic
   order, the rest by template arc length: :func:`kneeprep.geometry.param2d.rim_correspondence`),
   then ``n_even`` sweeps of 1-D diffusion of the parameters toward even arc-length spacing.

Used by the column fit of :mod:`kneeprep.geometry.morph` under ``MeshParams.rim_follow``
(default ``auto``: the articular rim of closed plate targets none of whose face holes is
followed; docs/meshing.md has the figures).
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

#: A neck is cut where the rim curve comes back within ``neck`` of itself after more than this
#: many ``neck`` lengths of arc (a half circle of diameter ``neck`` has 1.57).
NECK_ARC = 3.0


def _euler_circuits(e: np.ndarray) -> list[np.ndarray]:
    """Closed walks (vertex index arrays, first vertex not repeated) using every edge of the
    edge set ``e`` (k, 2) once, one per connected component (Hierholzer).  Vertices of odd
    degree (not expected for a face set's boundary) leave a component as open walks."""
    nb: dict[int, list[int]] = {}
    for i, (a, b) in enumerate(e):
        nb.setdefault(int(a), []).append(i); nb.setdefault(int(b), []).append(i)
    used = np.zeros(len(e), bool)
    ptr = {v: 0 for v in nb}
    walks = []
    for start in nb:
        if all(used[i] for i in nb[start]):
            continue
        stack, circuit = [start], []
        while stack:
            v = stack[-1]
            lst = nb[v]
            while ptr[v] < len(lst) and used[lst[ptr[v]]]:
                ptr[v] += 1
            if ptr[v] == len(lst):
                circuit.append(stack.pop())
            else:
                i = lst[ptr[v]]; used[i] = True
                a, b = int(e[i, 0]), int(e[i, 1])
                stack.append(b if a == v else a)
        walks.append(np.array(circuit[:-1] if circuit[0] == circuit[-1] else circuit, np.int64))
    return walks


def _resample_closed(pts: np.ndarray, ds: float) -> np.ndarray:
    """Points of the closed polyline ``pts`` (k, 3) every ``ds`` mm of arc (about)."""
    seg = np.linalg.norm(np.roll(pts, -1, axis=0) - pts, axis=1)
    s = np.r_[0.0, np.cumsum(seg)]
    L = s[-1]
    n = max(8, int(np.ceil(L / ds)))
    t = np.linspace(0.0, L, n, endpoint=False)
    closed = np.vstack([pts, pts[:1]])
    return np.stack([np.interp(t, s, closed[:, k]) for k in range(3)], axis=1)


def _arc(pts: np.ndarray) -> np.ndarray:
    seg = np.linalg.norm(np.roll(pts, -1, axis=0) - pts, axis=1)
    return np.r_[0.0, np.cumsum(seg)[:-1]], float(seg.sum())


def cut_necks(pts: np.ndarray, neck: float, arc_factor: float = NECK_ARC,
              max_cuts: int = 200, rank_sigma: float = 0.0) -> tuple[np.ndarray, list[float]]:
    """Drop the detours of a closed curve through its necks.

    Parameters
    ----------
    pts : (k, 3) float
        Closed curve, densely and evenly sampled (spacing well below ``neck``), mm.
    neck : float
        Two points closer than this [mm] whose arc distance (the shorter way round) exceeds
        ``arc_factor * neck`` are a neck: the shorter arc between them is dropped.
    arc_factor : float
        See ``neck``.
    max_cuts : int
        At most this many cuts (each removes at least ``arc_factor * neck`` of arc).
    rank_sigma : float
        0: each cut drops the longest detour of the curve.  > 0: the necks are the same, but
        the detour dropped is the longest as measured on the curve smoothed by a Gaussian of
        ``rank_sigma`` mm (the same samples; :func:`smooth_closed`), so a zigzag tooth of a
        noisy curve does not decide between two near-equal cuts.

    Returns
    -------
    pts : (j, 3) float
        The curve without the detours (its own points).
    cut : list of float
        Arc length [mm] of the curve dropped at each cut (largest first when ``rank_sigma`` is
        0).
    """
    pts = np.asarray(pts, float)
    cuts = []
    for _ in range(max_cuts):
        s, L = _arc(pts)
        pairs = cKDTree(pts).query_pairs(neck, output_type="ndarray")
        if len(pairs) == 0:
            break
        i, j = pairs[:, 0], pairs[:, 1]
        d = np.abs(s[j] - s[i])
        short = np.minimum(d, L - d)
        m = short > arc_factor * neck
        if not m.any():
            break
        rank = short
        if rank_sigma > 0:
            ss, Ls = _arc(smooth_closed(pts, rank_sigma))
            ds_ = np.abs(ss[j] - ss[i])
            rank = np.minimum(ds_, Ls - ds_)
        k = int(np.argmax(np.where(m, rank, -1.0)))
        a, b = (int(i[k]), int(j[k])) if i[k] < j[k] else (int(j[k]), int(i[k]))
        if d[k] <= L - d[k]:  # drop a+1 .. b-1
            keep = np.r_[np.arange(0, a + 1), np.arange(b, len(pts))]
        else:  # drop b+1 .. end and 0 .. a-1
            keep = np.arange(a, b + 1)
        cuts.append(float(short[k]))
        pts = pts[keep]
        if len(pts) < 8:
            raise ValueError(f"rim curve collapsed while cutting necks of {neck} mm")
    return pts, cuts


def smooth_closed(pts: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian smoothing [mm of arc, standard deviation ``sigma``] of an evenly sampled
    closed curve (k, 3), by circular convolution."""
    if sigma <= 0:
        return pts.copy()
    _, L = _arc(pts)
    n = len(pts)
    ds = L / n
    half = min(n // 2, int(np.ceil(4 * sigma / ds)))
    off = np.arange(-half, half + 1)
    w = np.exp(-0.5 * (off * ds / sigma) ** 2)
    w /= w.sum()
    out = np.zeros_like(pts)
    for o, wk in zip(off, w):
        out += wk * np.roll(pts, -o, axis=0)
    return out


class RimLoop:
    """A closed rim curve with its arc-length parameter.

    Parameters
    ----------
    pts : (k, 3) float
        Ordered points of the closed curve, mm (first point not repeated).
    """

    def __init__(self, pts: np.ndarray):
        from kneeprep.geometry.morph import Polyline
        self.pts = np.asarray(pts, float)
        self.s, self.length = _arc(self.pts)
        self.t = self.s / self.length
        self.poly = Polyline(self.pts, np.roll(self.pts, -1, axis=0))

    def closest(self, p: np.ndarray, k: int = 8):
        """Closest curve points of ``p`` (n, 3): (points (n, 3), distances (n,), segments (n,))."""
        return self.poly.closest(p, k)

    def point(self, t: np.ndarray) -> np.ndarray:
        """Curve points (n, 3) at loop parameters ``t`` (n,) (fraction of the length, cyclic)."""
        tt = np.mod(np.asarray(t, float), 1.0)
        closed = np.vstack([self.pts, self.pts[:1]])
        xp = np.r_[self.t, 1.0]
        return np.stack([np.interp(tt, xp, closed[:, k]) for k in range(3)], axis=1)


def rim_loop_points(v: np.ndarray, edges: np.ndarray, ds: float, neck: float, sigma: float,
                    onto=None) -> tuple[np.ndarray, dict, np.ndarray]:
    """The clean closed rim curve of a set of rim edges.

    Parameters
    ----------
    v : (n, 3) float
        Target vertices, mm.
    edges : (k, 2) int
        Rim edges (vertex indices), e.g. the articular/side boundary of a labelled target.
    ds : float
        Resampling spacing [mm] (well below ``neck`` and ``sigma``).
    neck, sigma : float
        Neck width [mm] cut (:func:`cut_necks`; 0 = none) and Gaussian smoothing width [mm]
        (:func:`smooth_closed`; 0 = none).
    onto : callable or None
        ``onto(p) -> (q, ...)``: puts the smoothed points back on the target surface.

    Returns
    -------
    pts : (j, 3) float
        The curve, evenly sampled about every ``ds`` mm.
    info : dict
        ``raw_length_mm`` (the longest walk), ``n_walks``, ``cut_mm`` (arc dropped at each
        neck), ``length_mm`` (the result).
    walk : (w,) int
        Vertex indices of the longest closed walk (the raw rim line).
    """
    walks = _euler_circuits(np.asarray(edges, np.int64))
    if not walks:
        raise ValueError("no rim edges")

    def length(w):
        return float(np.linalg.norm(v[np.roll(w, -1)] - v[w], axis=1).sum())
    lens = [length(w) for w in walks]
    w = walks[int(np.argmax(lens))]
    if len(w) < 3:
        raise ValueError("rim walk has fewer than 3 vertices")
    pts = _resample_closed(v[w], ds)
    cut = []
    if neck > 0:
        pts, cut = cut_necks(pts, neck)
        pts = _resample_closed(pts, ds)
    pts = smooth_closed(pts, sigma)
    if onto is not None:
        pts = onto(pts)[0]
    info = dict(raw_length_mm=float(max(lens)), n_walks=len(walks),
                cut_mm=[round(c, 2) for c in cut], length_mm=float(_arc(pts)[1]))
    return pts, info, w


def place_on_loop(rim_pts: np.ndarray, loop: RimLoop,
                  n_even: int = 0) -> tuple[np.ndarray, np.ndarray, dict]:
    """Place ordered rim nodes on a rim loop by an order-keeping correspondence.

    Parameters
    ----------
    rim_pts : (k, 3) float
        Current positions of the rim nodes, in their cyclic order round the template's rim, mm.
    loop : RimLoop
        The target's rim curve.
    n_even : int
        Sweeps of parameter diffusion (each moves a node's parameter half-way to the mean of
        its two neighbours'), evening out the arc-length spacing; 0 = the correspondence only.

    Returns
    -------
    pts : (k, 3) float
        Rim node positions on the loop.
    t : (k,) float
        Their loop parameters in [0, 1), cyclically increasing (or decreasing) with the order.
    info : dict
        ``n_anchors``, ``reversed``, ``spacing_mm`` (min / median / max arc spacing).
    """
    from kneeprep.geometry.param2d import rim_correspondence
    t, info = rim_correspondence(np.asarray(rim_pts, float), loop.pts)
    sign = -1.0 if info["reversed"] else 1.0
    u = np.unwrap(sign * t * 2 * np.pi) / (2 * np.pi)  # increasing, span ~1
    u = u - u[0]
    u = np.maximum.accumulate(u)
    k = len(u)
    for _ in range(n_even):
        ext = np.r_[u[-1] - 1.0, u, u[0] + 1.0]
        u = u + 0.5 * (0.5 * (ext[:-2] + ext[2:]) - u)
    t = np.mod(t[0] + sign * u, 1.0)
    gap = np.diff(np.r_[u, u[0] + 1.0]) * loop.length
    info = dict(n_anchors=info["n_anchors"], n_rim=k, reversed=info["reversed"],
                spacing_mm=[float(gap.min()), float(np.median(gap)), float(gap.max())])
    return loop.point(t), t, info


def rim_miss(line_a: np.ndarray, line_b: np.ndarray, nodes: np.ndarray, dist: float = 2.0,
             ds: float = 0.1) -> float:
    """Length [mm] of a rim line (segments ``line_a`` -> ``line_b``, (k, 3) each) farther than
    ``dist`` mm from every node (n, 3): the rim the mesh's rim nodes do not reach."""
    seg = line_b - line_a
    L = np.linalg.norm(seg, axis=1)
    n = np.maximum(1, np.ceil(L / ds).astype(int))
    idx = np.repeat(np.arange(len(L)), n)
    frac = (np.concatenate([np.arange(m) for m in n]) + 0.5) / n[idx]
    p = line_a[idx] + frac[:, None] * seg[idx]
    d = cKDTree(nodes).query(p)[0]
    return float((L[idx] / n[idx])[d > dist].sum())


def plate_rim_loops(tgt, rim_edges: dict, neck: float, sigma: float, ds: float = 0.1):
    """Clean rim curves of a closed plate target's faces.

    Parameters
    ----------
    tgt : kneeprep.geometry.morph.Surface
        The target (mm); the curves are put back on it.
    rim_edges : dict
        ``{face: (k, 2) int}`` rim edges of each face (e.g. ``top``, ``bottom``).
    neck, sigma, ds : float
        See :func:`rim_loop_points` [mm].

    Returns
    -------
    loops : dict
        ``{face: RimLoop}``.
    info : dict
        ``{face: rim_loop_points info}``.
    """
    loops, info = {}, {}
    for key, e in rim_edges.items():
        pts, inf, _ = rim_loop_points(tgt.v, e, ds, neck, sigma, onto=tgt.closest)
        loops[key] = RimLoop(pts); info[key] = inf
    return loops, info


def rim_line_report(v: np.ndarray, rim_edges: dict, rim_nodes: dict, dist: float = 2.0) -> dict:
    """Length of each face's raw rim line (its longest closed walk of rim edges) and the part
    farther than ``dist`` mm from every rim node of that face.

    Parameters
    ----------
    v : (n, 3) float
        Target vertices, mm.
    rim_edges : dict
        ``{face: (k, 2) int}`` raw rim edges.
    rim_nodes : dict
        ``{face: (m, 3) float}`` the mesh's rim node positions on that face.
    dist : float
        Distance [mm].

    Returns
    -------
    dict
        ``{face: {"length_mm", "missed_mm"}}``.
    """
    out = {}
    for key, e in rim_edges.items():
        walks = _euler_circuits(np.asarray(e, np.int64))
        if not walks or key not in rim_nodes:
            continue
        lens = [float(np.linalg.norm(v[np.roll(w, -1)] - v[w], axis=1).sum()) for w in walks]
        w = walks[int(np.argmax(lens))]
        a = v[w]; b = v[np.roll(w, -1)]
        out[key] = dict(length_mm=float(max(lens)),
                        missed_mm=rim_miss(a, b, rim_nodes[key], dist))
    return out

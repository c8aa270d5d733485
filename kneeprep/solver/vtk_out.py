"""VTU/PVD time series of a run for ParaView.

One ``frame_XXXX.vtu`` per written frame holding every rigid-body surface
(triangles, moved to the frame's pose) and every hex body (hexahedra at the
frame's node positions), with cell data ``part`` (index into the PVD's
``parts`` comment) and point data ``displacement`` [mm]; ``series.pvd``
lists the frames with their times [s].  Files are written atomically.
"""
from __future__ import annotations

from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

from ..io_util import atomic_path, write_text_atomic
from ..model.model import Model
from ..model.results import Results


def write_series(model: Model, results: Results, out_dir: str | Path, max_frames: int = 60) -> Path:
    """Write the series; returns the path of ``series.pvd``.

    Parameters
    ----------
    model : the Model that was run (surfaces, hex connectivity).
    results : its Results (poses, hex positions).
    out_dir : folder for the .vtu files and series.pvd.
    max_frames : frames are evenly subsampled to at most this many.
    """
    import meshio

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    n = len(results.time)
    frames = np.unique(np.linspace(0, n - 1, min(n, max_frames)).round().astype(int)) if n else []
    bidx = {nm: i for i, nm in enumerate(results.body_names)}
    parts = []
    for b in model.bodies:
        for sname, s in b.surfaces.items():
            parts.append(("tri", b.name, sname, np.asarray(s.vertices, float), np.asarray(s.faces, np.int64)))
    for h in model.hex_bodies:
        parts.append(("hex", h.name, "", np.asarray(h.nodes, float), np.asarray(h.elements, np.int64)))
    entries = []
    for fi in frames:
        pts, cells, part_id, disp = [], [], [], []
        off = 0
        for pi, (kind, body, _, X, conn) in enumerate(parts):
            if kind == "tri":
                T = results.body_poses[fi, bidx[body]]
                x = X @ T[:3, :3].T + T[:3, 3]
                cells.append(("triangle", conn + off))
            else:
                x = results.hex_positions[body][fi]
                cells.append(("hexahedron", conn + off))
            pts.append(x)
            disp.append(x - X)
            part_id.append(np.full(len(conn), pi, np.int32))
            off += len(x)
        if not pts:
            continue
        mesh = meshio.Mesh(np.concatenate(pts), cells, point_data={"displacement": np.concatenate(disp)},
                           cell_data={"part": part_id})
        name = f"frame_{int(fi):05d}.vtu"
        with atomic_path(out_dir / name) as tmp:
            meshio.write(tmp, mesh, file_format="vtu")
        entries.append((float(results.time[fi]), name))
    names = "; ".join(f"{i}={k}:{b}{('/' + s) if s else ''}" for i, (k, b, s, _, _) in enumerate(parts))
    lines = ['<?xml version="1.0"?>',
             '<VTKFile type="Collection" version="0.1" byte_order="LittleEndian">',
             f"<!-- parts: {names.replace('--', '-')} -->",
             "  <Collection>"]
    for t, nm in entries:
        lines.append(f'    <DataSet timestep="{t:.9g}" group="" part="0" file={quoteattr(nm)}/>')
    lines += ["  </Collection>", "</VTKFile>", ""]
    pvd = out_dir / "series.pvd"
    write_text_atomic(pvd, "\n".join(lines))
    return pvd

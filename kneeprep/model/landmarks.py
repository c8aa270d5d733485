"""Digitized landmarks: read 3D Slicer markups, legacy .fcsv and CSV; transform into the model
frame; snap onto bone surfaces.

Frames: the specimen frame is ITK/DICOM LPS (mm).  Slicer ``.mrk.json`` files say
``coordinateSystem`` "LPS" or "RAS" (RAS -> LPS flips x and y); legacy ``.fcsv`` files carry a
``# CoordinateSystem = ...`` header (``0``/``RAS`` or ``1``/``LPS``; RAS when absent); CSV files
have columns ``name,x,y,z`` and optionally ``frame`` per row, or take the ``frame`` argument
(default LPS).  An optional 4x4 ``transform`` (LPS specimen -> model frame) is applied after.
"""
from __future__ import annotations

import csv
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import KneeprepError

RAS_TO_LPS = np.diag([-1.0, -1.0, 1.0])


@dataclass
class Landmarks:
    """Named points [mm] in one frame. ``points``: name -> (3,); ``frame``: frame name;
    ``source``: file; ``transforms``: transforms applied (name -> 4x4)."""
    points: dict[str, np.ndarray]
    frame: str = "LPS"
    source: str = ""
    transforms: dict[str, np.ndarray] = field(default_factory=dict)

    def __contains__(self, name: str) -> bool:
        return name in self.points

    def get(self, name: str) -> np.ndarray:
        if name not in self.points:
            raise KneeprepError(f"{self.source or 'landmarks'}: unknown landmark {name!r}; "
                                f"known: {', '.join(sorted(self.points)) or '(none)'}")
        return self.points[name]

    def region_names(self, prefix: str) -> list[str]:
        """Names of the points of :meth:`region` ``prefix`` in the same order."""
        if prefix in self.points:
            return [prefix]
        idx = [(int(n[len(prefix) + 1:]), n) for n in self.points
               if n.startswith(prefix + "_") and n[len(prefix) + 1:].isdigit()]
        return [n for _, n in sorted(idx)]

    def region(self, prefix: str) -> np.ndarray | None:
        """Points named ``prefix`` or ``prefix_<i>`` (i = 1, 2, ...), as (n, 3) in index order;
        None if there are none."""
        if prefix in self.points:
            return self.points[prefix][None, :]
        idx = []
        for n in self.points:
            if n.startswith(prefix + "_") and n[len(prefix) + 1:].isdigit():
                idx.append((int(n[len(prefix) + 1:]), n))
        if not idx:
            return None
        return np.array([self.points[n] for _, n in sorted(idx)])

    def transformed(self, T: np.ndarray, frame: str = "model") -> "Landmarks":
        """A copy with every point mapped by the 4x4 ``T``."""
        T = np.asarray(T, float)
        if T.shape != (4, 4):
            raise KneeprepError(f"landmark transform must be 4x4, got {T.shape}")
        pts = {k: T[:3, :3] @ v + T[:3, 3] for k, v in self.points.items()}
        tr = dict(self.transforms)
        tr[f"{self.frame}->{frame}"] = T
        return Landmarks(pts, frame, self.source, tr)


def _frame_name(s: str, where: str) -> str:
    t = str(s).strip().upper()
    if t in ("RAS", "0"):
        return "RAS"
    if t in ("LPS", "1"):
        return "LPS"
    raise KneeprepError(f"{where}: unknown coordinate system {s!r} (expected RAS or LPS)")


def _to_lps(p: np.ndarray, frame: str) -> np.ndarray:
    return RAS_TO_LPS @ p if frame == "RAS" else p


def _add(points, name, p, where):
    if not name:
        raise KneeprepError(f"{where}: a landmark has no name")
    if name in points:
        raise KneeprepError(f"{where}: duplicate landmark name {name!r}")
    p = np.asarray(p, float)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise KneeprepError(f"{where}: landmark {name!r} has a bad position {p.tolist()}")
    points[name] = p


def _read_mrk_json(path: Path, frame: str | None) -> dict:
    try:
        doc = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise KneeprepError(f"{path}: not valid JSON: {e}") from None
    points = {}
    for mi, mk in enumerate(doc.get("markups", [])):
        cs = _frame_name(frame or mk.get("coordinateSystem", "LPS"), f"{path}: markups[{mi}].coordinateSystem")
        for ci, cp in enumerate(mk.get("controlPoints", [])):
            where = f"{path}: markups[{mi}].controlPoints[{ci}]"
            if "position" not in cp:
                raise KneeprepError(f"{where}: no position")
            _add(points, cp.get("label", ""), _to_lps(np.asarray(cp["position"], float), cs), where)
    if "markups" not in doc:
        raise KneeprepError(f"{path}: no 'markups' key (not a Slicer markups file)")
    return points


def _read_fcsv(path: Path, frame: str | None) -> dict:
    cs = "RAS"
    columns = ["id", "x", "y", "z", "ow", "ox", "oy", "oz", "vis", "sel", "lock", "label", "desc", "associatedNodeID"]
    points = {}
    for ln, line in enumerate(path.read_text().splitlines(), start=1):
        if line.startswith("#"):
            body = line[1:].strip()
            if body.lower().startswith("coordinatesystem"):
                cs = _frame_name(body.split("=", 1)[1], f"{path}: line {ln}")
            elif body.lower().startswith("columns"):
                columns = [c.strip() for c in body.split("=", 1)[1].split(",")]
            continue
        if not line.strip():
            continue
        vals = next(csv.reader([line]))
        row = dict(zip(columns, vals))
        try:
            p = np.array([float(row["x"]), float(row["y"]), float(row["z"])])
        except (KeyError, ValueError):
            raise KneeprepError(f"{path}: line {ln}: expected x, y, z numbers") from None
        cs_used = _frame_name(frame, f"{path}") if frame else cs
        _add(points, row.get("label", ""), _to_lps(p, cs_used), f"{path}: line {ln}")
    return points


def _read_csv(path: Path, frame: str | None) -> dict:
    points = {}
    with open(path, newline="") as fh:
        rows = [r for r in csv.reader(fh) if r and not r[0].lstrip().startswith("#")]
    if not rows:
        raise KneeprepError(f"{path}: empty landmark file")
    head = [h.strip().lower() for h in rows[0]]
    for need in ("name", "x", "y", "z"):
        if need not in head:
            raise KneeprepError(f"{path}: CSV header needs columns name,x,y,z (got {rows[0]})")
    for ln, r in enumerate(rows[1:], start=2):
        row = dict(zip(head, r))
        try:
            p = np.array([float(row["x"]), float(row["y"]), float(row["z"])])
        except ValueError:
            raise KneeprepError(f"{path}: line {ln}: expected numbers for x, y, z, got {r}") from None
        cs = _frame_name(frame or row.get("frame") or "LPS", f"{path}: line {ln}")
        _add(points, row["name"].strip(), _to_lps(p, cs), f"{path}: line {ln}")
    return points


def read_landmarks(path: str | Path, frame: str | None = None, transform=None) -> Landmarks:
    """Read landmarks into the specimen frame (LPS, mm), optionally mapped into the model frame.

    Parameters
    ----------
    path : .mrk.json (Slicer markups), .fcsv (legacy Slicer) or .csv (name,x,y,z[,frame]).
    frame : "RAS" / "LPS" overriding what the file says (None = the file's own, CSV default LPS).
    transform : optional (4, 4) specimen(LPS) -> model frame.

    Raises
    ------
    KneeprepError for a missing/unknown file type, bad numbers, duplicate or empty names.
    """
    path = Path(path)
    if not path.exists():
        raise KneeprepError(f"{path}: landmark file not found")
    name = path.name.lower()
    if name.endswith(".json"):
        pts = _read_mrk_json(path, frame)
    elif name.endswith(".fcsv"):
        pts = _read_fcsv(path, frame)
    elif name.endswith(".csv"):
        pts = _read_csv(path, frame)
    else:
        raise KneeprepError(f"{path}: unknown landmark file type (expected .mrk.json, .fcsv or .csv)")
    lm = Landmarks(pts, "LPS", str(path))
    if transform is not None:
        lm = lm.transformed(transform, "model")
    return lm


# ---------------------------------------------------------------------------
def closest_points(surface, points) -> tuple[np.ndarray, np.ndarray]:
    """Exact closest points on a triangulated surface: ((n, 3) points, (n,) distances [mm])."""
    import trimesh
    m = trimesh.Trimesh(np.asarray(surface.vertices, float), np.asarray(surface.faces), process=False)
    q, d, _ = trimesh.proximity.closest_point(m, np.atleast_2d(np.asarray(points, float)))
    return np.asarray(q), np.asarray(d)


def snap_to_bone(points, bone: str, bones: dict, *, max_distance: float = 5.0,
                 names: list[str] | None = None, check_other: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Snap attachment points onto their declared bone.

    Parameters
    ----------
    points : (n, 3) [mm], model frame.
    bone : declared bone name; bones : name -> TriSurface of every bone (to detect the wrong bone).
    max_distance : a point farther than this from the declared bone is an error [mm].
    names : labels for messages.

    Returns
    -------
    snapped (n, 3), moved (n,) [mm].

    Raises
    ------
    KneeprepError : unknown bone; point far from its bone; point closer to another bone than to
        the declared one (and farther than 0.5 mm from the declared one).
    """
    P = np.atleast_2d(np.asarray(points, float))
    names = names or [f"point {i}" for i in range(len(P))]
    if bone not in bones:
        raise KneeprepError(f"snap: unknown bone {bone!r} for {names[0]}; bones: {', '.join(bones)}")
    q, d = closest_points(bones[bone], P)
    d_other = {o: closest_points(surf, P)[1] for o, surf in bones.items() if o != bone and check_other}
    for i in range(len(P)):
        nearest = min([d[i]] + [v[i] for v in d_other.values()])
        if nearest > max_distance:
            raise KneeprepError(f"landmark {names[i]}: {nearest:.2f} mm from the nearest bone surface "
                                f"(limit {max_distance} mm): far from any bone (wrong frame or units?)")
        if d_other:
            other = min(d_other, key=lambda o: d_other[o][i])
            v = d_other[other]
            if v[i] < d[i] and d[i] > 0.5:
                raise KneeprepError(f"landmark {names[i]}: declared on {bone} but it is closer to {other} "
                                    f"({v[i]:.2f} mm) than to {bone} ({d[i]:.2f} mm): wrong bone?")
        if d[i] > max_distance:
            raise KneeprepError(f"landmark {names[i]}: {d[i]:.2f} mm from the {bone} surface "
                                f"(limit {max_distance} mm)")
    return q, d

"""Regenerate the compact lenhart2015 sample specimen from the collected public data.

Usage::

    python make_lenhart2015.py SRC_DIR [OUT_DIR]

SRC_DIR is a copy of the collected OpenSim-JAM lenhart2015 folder (the one whose SOURCE.md lists
the repositories and commits).  OUT_DIR defaults to this script's folder.  What it does (also in
SOURCE.md):

* meshes: metres -> millimetres, written as binary STL in the model frame (OpenSim
  ``tibia_proximal_r`` at the reference pose, where ``femur_distal_r == tibia_proximal_r``);
  patella meshes moved by the default patellofemoral translation (pf_tx, pf_ty, pf_tz) =
  (53, 5, 4) mm with zero pf rotations (the pose at which the ligament table's slack lengths
  reproduce the SIMM reference strains); bone meshes decimated (fast-simplification), cartilage
  and meniscus meshes kept at full resolution; tibial cartilage split into its medial and lateral
  connected components.
* ligament table: metres -> mm, patella attachment points expressed in the model frame too.
* .sto/.mot trials: reduced to time + knee / patellofemoral coordinates (angles in degrees,
  translations in mm) and written as CSV.
"""
from __future__ import annotations

import csv
import shutil
import sys
from pathlib import Path

import numpy as np

M_TO_MM = 1000.0
#: default patellofemoral coordinates of lenhart2015.osim (pf_tx_r, pf_ty_r, pf_tz_r) [m]
PATELLA_OFFSET_MM = np.array([0.053, 0.005, 0.004]) * M_TO_MM

KNEE_COORDS = ["knee_flex_r", "knee_add_r", "knee_rot_r", "knee_tx_r", "knee_ty_r", "knee_tz_r"]
PF_COORDS = ["pf_flex_r", "pf_rot_r", "pf_tilt_r", "pf_tx_r", "pf_ty_r", "pf_tz_r"]

# (source file, output name, decimate-to face count or None, offset)
MESHES = [
    ("lenhart2015-R-tibia-bone.stl", "tibia.stl", 12000, None),
    ("lenhart2015-R-fibula-bone.stl", "fibula.stl", 4000, None),
    ("lenhart2015-R-patella-bone.stl", "patella.stl", 8000, "patella"),
    ("lenhart2015-R-femur-subchondral-bone.stl", "femur_subchondral_bone.stl", 10000, None),
    ("lenhart2015-R-tibia-subchondral-bone.stl", "tibia_subchondral_bone.stl", None, None),
    ("lenhart2015-R-femur-cartilage_EXTRACTED.stl", "femoral_cartilage.stl", None, None),
    ("lenhart2015-R-patella-cartilage.stl", "patellar_cartilage.stl", None, "patella"),
    ("smith2019-R-medial-meniscus.stl", "medial_meniscus.stl", None, None),
    ("smith2019-R-lateral-meniscus.stl", "lateral_meniscus.stl", None, None),
    ("smith2019-R-medial-meniscus-superior.stl", "medial_meniscus_superior.stl", None, None),
    ("smith2019-R-medial-meniscus-inferior.stl", "medial_meniscus_inferior.stl", None, None),
    ("smith2019-R-lateral-meniscus-superior.stl", "lateral_meniscus_superior.stl", None, None),
    ("smith2019-R-lateral-meniscus-inferior.stl", "lateral_meniscus_inferior.stl", None, None),
]


def _load(path):
    import trimesh
    return trimesh.load(path, force="mesh", process=True)


def _write(mesh, path):
    import trimesh
    path.parent.mkdir(parents=True, exist_ok=True)
    mesh.export(path, file_type="stl")  # trimesh writes binary STL
    return trimesh


def convert_meshes(src: Path, out: Path) -> list[dict]:
    import fast_simplification
    import trimesh
    rows = []
    for name, dest, target, offset in MESHES:
        m = _load(src / "Geometry" / name)
        v = np.asarray(m.vertices) * M_TO_MM
        f = np.asarray(m.faces)
        n0 = len(f)
        if target is not None and len(f) > target:
            v, f = fast_simplification.simplify(v.astype(np.float32), f.astype(np.int32),
                                                target_reduction=1.0 - target / len(f))
            v = v.astype(np.float64)
        if offset == "patella":
            v = v + PATELLA_OFFSET_MM
        mesh = trimesh.Trimesh(v, f, process=True)
        _write(mesh, out / "surfaces" / dest)
        rows.append({"file": f"surfaces/{dest}", "source": f"Geometry/{name}", "faces_source": n0,
                     "faces": len(mesh.faces), "watertight": bool(mesh.is_watertight)})
    # tibial cartilage: two connected components, medial (z < 0) and lateral (z > 0)
    m = _load(src / "Geometry" / "lenhart2015-R-tibia-cartilage.stl")
    for part in m.split(only_watertight=False):
        side = "medial" if part.centroid[2] < 0 else "lateral"
        mesh = trimesh.Trimesh(np.asarray(part.vertices) * M_TO_MM, part.faces, process=True)
        _write(mesh, out / "surfaces" / f"{side}_tibial_cartilage.stl")
        rows.append({"file": f"surfaces/{side}_tibial_cartilage.stl",
                     "source": "Geometry/lenhart2015-R-tibia-cartilage.stl", "faces_source": len(part.faces),
                     "faces": len(mesh.faces), "watertight": bool(mesh.is_watertight)})
    return rows


def convert_ligaments(src: Path, out: Path) -> None:
    rows = list(csv.DictReader(open(src / "derived" / "ligaments_lenhart2015.csv")))
    cols = ["bundle", "group", "p1_body", "p1_x_mm", "p1_y_mm", "p1_z_mm", "p2_body", "p2_x_mm",
            "p2_y_mm", "p2_z_mm", "wrap_objects", "linear_stiffness_N", "slack_length_mm",
            "simm_reference_strain"]
    body_map = {"femur_distal_r": "femur", "tibia_proximal_r": "tibia", "patella_r": "patella"}
    dest = out / "ligaments" / "ligaments_lenhart2015.csv"
    dest.parent.mkdir(parents=True, exist_ok=True)
    with open(dest, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(cols)
        for r in rows:
            if r["p1_body"] not in body_map or r["p2_body"] not in body_map:
                continue  # ITB (pelvis -> tibia_r with a via point) is a muscle-path element, dropped
            out_row = [r["bundle"], r["group"]]
            for k in ("p1", "p2"):
                p = np.array([float(r[f"{k}_{c}"]) for c in "xyz"]) * M_TO_MM
                if r[f"{k}_body"] == "patella_r":
                    p = p + PATELLA_OFFSET_MM
                out_row += [body_map[r[f"{k}_body"]]] + [f"{x:.6f}" for x in p]
            out_row += [r["wrap_objects"], r["linear_stiffness_N"],
                        f"{float(r['slack_length_m']) * M_TO_MM:.6f}", r["simm_reference_strain"]]
            w.writerow(out_row)


def _read_sto(path: Path):
    lines = Path(path).read_text().splitlines()
    i = next(k for k, l in enumerate(lines) if l.strip().lower() == "endheader")
    header = lines[:i]
    body = [l for l in lines[i + 1:] if l.strip()]
    names = body[0].split()
    data = np.array([[float(x) for x in l.split()] for l in body[1:]])
    in_deg = any(l.replace(" ", "").lower() == "indegrees=yes" for l in header)
    return names, data, in_deg


def _write_csv(path: Path, names, cols, comment):
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as fh:
        fh.write(f"# {comment}\n")
        w = csv.writer(fh)
        w.writerow(names)
        for row in np.column_stack(cols):
            w.writerow([f"{x:.9g}" for x in row])


def reduce_states(src: Path, dest: Path, comment: str) -> None:
    names, data, in_deg = _read_sto(src)
    out_names, cols = ["time_s"], [data[:, 0]]
    for c in KNEE_COORDS + PF_COORDS:
        joint = "knee_r" if c.startswith("knee") else "pf_r"
        key = f"/jointset/{joint}/{c}/value"
        col = data[:, names.index(key)]
        if c.split("_")[-2] in ("tx", "ty", "tz"):  # translation
            out_names.append(f"{c}_mm"); cols.append(col * M_TO_MM)
        else:
            out_names.append(f"{c}_deg"); cols.append(col if in_deg else np.degrees(col))
    _write_csv(dest, out_names, cols, comment)


def convert_trials(src: Path, out: Path) -> None:
    # dynamic MRI measured body transforms: 4x4 in ground, translations m -> mm
    for trial in ("passive", "elastic"):
        shutil.copyfile(src / "experimental_data/dynamic_mri" / f"{trial}_body_transformations.sto",
                        out / "measured/dynamic_mri" / f"{trial}_body_transformations.sto")  # verbatim (m)
        names, data, _ = _read_sto(src / "experimental_data/dynamic_mri" / f"{trial}_body_transformations.sto")
        cols, out_names = [data[:, 0]], ["frame"]
        for j, n in enumerate(names[1:], start=1):
            col = data[:, j]
            if n[-3:] in ("T14", "T24", "T34"):
                col = col * M_TO_MM
                n = n + "_mm"
            out_names.append(n); cols.append(col)
        _write_csv(out / "measured/dynamic_mri" / f"{trial}_body_transformations.csv", out_names, cols,
                   f"MEASURED dynamic MRI, {trial} loading; 4x4 ground transforms of femur_distal_r, "
                   "tibia_proximal_r, patella_r (rotation unitless, T14/T24/T34 in mm); 'frame' = original time column (frame index)")
    for proto in ("halfhz", "elastic", "inertia"):
        names, data, _ = _read_sto(src / "experimental_data/dynamic_mri" / f"kfec_{proto}.mot")
        out_names, cols = [], []
        for j, n in enumerate(names):
            col = data[:, j]
            if n == "time":
                n = "time_s"
            elif n.endswith(("_deg",)) or n in ("knee_flex_r", "ankle_flex_r"):
                n = n + "_deg"  # .mot angles are in degrees (header has no inDegrees=no)
            elif "_force_p" in n:
                col = col * M_TO_MM; n = n + "_mm"
            elif "_force_v" in n:
                n = n + "_N"
            elif "_torque_" in n:
                col = col * M_TO_MM; n = n + "_Nmm"
            out_names.append(n); cols.append(col)
        _write_csv(out / "measured/dynamic_mri" / f"kfec_{proto}.csv", out_names, cols,
                   f"dynamic MRI loading protocol kfec_{proto}.mot (input to the simulation, not measured); "
                   "points in tibia_r frame mm, forces N, torques N mm")
    ref = src / "reference_simulations"
    rd = out / "reference_simulations"
    reduce_states(ref / "anterior_laxity/anterior_laxity_states.sto", rd / "anterior_laxity/healthy_states.csv",
                  "SIMULATED by COMAK/forsim (lenhart2015.osim), healthy; knee_r and pf_r coordinates")
    reduce_states(ref / "anterior_laxity/anterior_laxity_acld_states.sto", rd / "anterior_laxity/acld_states.csv",
                  "SIMULATED by COMAK/forsim (lenhart2015_acld.osim), ACL removed; knee_r and pf_r coordinates")
    reduce_states(ref / "passive_flexion/passive_flexion_states.sto", rd / "passive_flexion/states.csv",
                  "SIMULATED by COMAK/forsim (lenhart2015.osim) passive flexion; knee_r and pf_r coordinates")
    for sub in ("anterior_laxity", "passive_flexion"):
        names, data, in_deg = _read_sto(ref / sub / "prescribed_coordinates.sto")
        out_names = ["time_s"] + [f"{n}_deg" for n in names[1:]]
        # these input files carry angles in degrees (values 0..25 / 0..90; no inDegrees header)
        cols = [data[:, 0]] + [data[:, j] for j in range(1, len(names))]
        _write_csv(rd / sub / "prescribed_coordinates.csv", out_names, cols,
                   f"{sub} prescribed coordinates (input to the simulation)")
    names, data, _ = _read_sto(ref / "anterior_laxity/external_loads.sto")
    out_names, cols = [], []
    for j, n in enumerate(names):
        col = data[:, j]
        if n == "time":
            n = "time_s"
        elif "_force_v" in n:
            n = n + "_N"
        elif "_force_p" in n:
            col = col * M_TO_MM; n = n + "_mm"
        elif "_torque_" in n:
            col = col * M_TO_MM; n = n + "_Nmm"
        out_names.append(n); cols.append(col)
    _write_csv(rd / "anterior_laxity/external_loads.csv", out_names, cols,
               "anterior laxity external force on tibia_proximal_r, expressed in tibia_proximal_r (force N, point mm)")


def main(argv):
    src = Path(argv[1])
    out = Path(argv[2]) if len(argv) > 2 else Path(__file__).resolve().parent
    shutil.copyfile(src / "LICENSE", out / "LICENSE")
    rows = convert_meshes(src, out)
    convert_ligaments(src, out)
    convert_trials(src, out)
    for r in rows:
        print(r)


if __name__ == "__main__":
    main(sys.argv)

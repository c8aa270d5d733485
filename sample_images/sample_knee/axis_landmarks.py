"""Constructed long-axis landmarks of the sample knee (femur_proximal, tibia_distal).

    python sample_images/sample_knee/axis_landmarks.py          # rewrites landmarks.mrk.json

The CT field of view crops the femur 32 mm above the epicondyles and the tibia 38 mm below the
plateau, so no digitized shaft point exists and the geometric `femur_shaft` / `tibia_shaft`
points lie in the metaphyses (whose centroids are not on the shaft axes: the tibial one tilts
the tibial axis by about 20 deg sagittally).  The label map reaches farther (femur to z = +70 mm,
tibia to z = -70 mm, LPS), so the diaphysis direction of each bone is fitted here through the
centroids of 1 mm slabs of the label map OUTSIDE the CT field of view (femur z 45..67 mm, tibia
z -68..-47 mm; principal direction of the centroids) and the point is placed 100 mm from the
knee origin along it: femur_proximal = epicondyle midpoint + 100 mm x (superior diaphysis
direction); tibia_distal = plateau midpoint - 100 mm x (superior diaphysis direction).  These are
stand-ins for points digitized on the specimen's shafts, made from the real anatomy of this knee.
"""
from pathlib import Path
import json

import numpy as np

HERE = Path(__file__).resolve().parent
LABELS = HERE / "SAG_3D_DESS_RIGHT_bones_cart_men_fib-label.nrrd"
MARKUPS = HERE / "landmarks.mrk.json"
RANGES = {"femur": (5, 45.0, 67.0), "tibia": (6, -68.0, -47.0)}  # label value, z range [mm, LPS]


def diaphysis_axis(label_path=LABELS, bone="femur") -> tuple[np.ndarray, np.ndarray]:
    """(point, unit superior direction) of the diaphysis line fitted through slab centroids."""
    import SimpleITK as sitk
    img = sitk.ReadImage(str(label_path))
    a = sitk.GetArrayFromImage(img)
    lab, z0, z1 = RANGES[bone]
    idx = np.argwhere(a == lab)[:, ::-1].astype(float)
    D = np.array(img.GetDirection()).reshape(3, 3)
    p = (D @ (idx * np.array(img.GetSpacing())).T).T + np.array(img.GetOrigin())
    cs = []
    for z in np.arange(z0, z1 + 1e-9, 1.0):
        s = p[np.abs(p[:, 2] - z) < 0.5]
        if len(s) > 100:
            cs.append(s.mean(axis=0))
    cs = np.array(cs)
    c = cs.mean(axis=0)
    u = np.linalg.svd(cs - c)[2][0]
    return c, (u if u[2] > 0 else -u)


def main():
    mk = json.loads(MARKUPS.read_text())
    cps = mk["markups"][0]["controlPoints"]
    pos = {c["label"]: np.array(c["position"], float) for c in cps}
    _, uf = diaphysis_axis(bone="femur")
    _, ut = diaphysis_axis(bone="tibia")
    fo = 0.5 * (pos["femur_medial_epicondyle"] + pos["femur_lateral_epicondyle"])
    to = 0.5 * (pos["tibia_plateau_medial"] + pos["tibia_plateau_lateral"])
    new = {"femur_proximal": (fo + 100.0 * uf, "constructed, not digitized: epicondyle midpoint + 100 mm along the "
                              "femoral diaphysis direction fitted to the label map at z 45..67 mm (outside the CT "
                              "field of view); see axis_landmarks.py"),
           "tibia_distal": (to - 100.0 * ut, "constructed, not digitized: plateau midpoint - 100 mm along the tibial "
                            "diaphysis direction fitted to the label map at z -68..-47 mm (outside the CT field of "
                            "view); see axis_landmarks.py")}
    template = next(c for c in cps if c["label"] == "femur_seed")
    for name, (p, desc) in new.items():
        cp = next((c for c in cps if c["label"] == name), None)
        if cp is None:
            cp = json.loads(json.dumps(template))
            cp["id"] = str(max(int(c["id"]) for c in cps) + 1)
            cp["label"] = name
            cps.append(cp)
        cp["position"] = [round(float(x), 3) for x in p]
        cp["description"] = desc
    mk["markups"][0]["lastUsedControlPointNumber"] = len(cps)
    MARKUPS.write_text(json.dumps(mk, indent=2) + "\n")
    print("femur axis", uf.round(4), "tibia axis", ut.round(4),
          "angle between them [deg]", round(float(np.degrees(np.arccos(uf @ ut))), 2))
    for name, (p, _) in new.items():
        print(name, p.round(3))


if __name__ == "__main__":
    main()

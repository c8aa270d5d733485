"""Ligament library: default parameters of the tibiofemoral and patellofemoral structures,
the lenhart2015 atlas table, and atlas mapping of attachments onto a specimen.

Structure names (kneeprep): tibiofemoral ``ACLam, ACLpl, PCLal, PCLpm, LCL, PFL, MCL, dMCL, POL,
ALS, PCAPm, PCAPl``; patellofemoral ``PT, QT, MPFL, LPFL``.

Sources of the default numbers (per bundle stiffness k [N per unit strain], bundle count, mean
reference strain):

* lenhart2015 = the Blankevoort1991Ligament set of lenhart2015.osim (Lenhart et al. 2015, Ann
  Biomed Eng 43:2675; github.com/clnsmith/opensim-jam commit fb777056) with the SIMM
  ``ReferenceStrain`` values of JKRLfbkid.msl (opensim-jam-org/jam-resources commit 73306a0f).
  The table ships in sample_images/lenhart2015/ligaments/ and kneeprep/data/.  Mapping of its
  groups: MCLs -> MCL, MCLd -> dMCL, MCLp -> POL (posteromedial / posterior oblique bundles),
  pCAP split by the femoral attachment side (z < 0 medial) -> PCAPm / PCAPl, mPFL -> MPFL,
  lPFL -> LPFL.  Mean reference strains below are the means of the SIMM values of each group.
* ALS: the anterolateral structure is not in lenhart2015.  Stiffness 20 N/mm (Kennedy M.I. et
  al. 2015, Am J Sports Med 43:1606, anterolateral ligament tensile test) times an assumed slack
  length of 35 mm = 700 N per unit strain, one bundle, reference strain 0 (assumed).  It has no
  atlas attachment: it needs digitized points.
* QT: the quadriceps tendon is a muscle path in lenhart2015 (no ligament); its spring default
  assumes the per-bundle stiffness of the patellar tendon (lenhart2015 PT, 3000 N per unit
  strain).  In the knee-simulator case the quadriceps is an actuator, not this spring.
* linear-limit strain e_l = 0.03 for all (Blankevoort & Huiskes 1991, J Biomech Eng 113:263;
  OpenSim transition_strain 0.06).
"""
from __future__ import annotations

import csv
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from ..errors import KneeprepError

DATA_DIR = Path(__file__).resolve().parent.parent / "data"
LENHART2015_TABLE = DATA_DIR / "ligaments_lenhart2015.csv"

LENHART_SOURCE = "lenhart2015.osim (Lenhart et al. 2015) + SIMM JKRLfbkid.msl ReferenceStrain"


@dataclass(frozen=True)
class LigamentDefault:
    """Library entry of one structure.

    stiffness: k per bundle [N per unit strain]; n_bundles: default bundle count;
    linear_strain: e_l [-]; reference_strain: strain in the reference pose [-];
    bodies: (body of attachment a, body of attachment b);
    atlas_groups: lenhart2015 table groups that hold its bundles; atlas_side: "medial" /
    "lateral" filter on the femoral attachment (pCAP), or None.
    """
    structure: str
    bodies: tuple[str, str]
    stiffness: float
    n_bundles: int
    reference_strain: float
    linear_strain: float = 0.03
    atlas_groups: tuple[str, ...] = ()
    atlas_side: str | None = None
    joint: str = "tf"
    source: str = LENHART_SOURCE


_F, _T, _P = "femur", "tibia", "patella"
LIBRARY: dict[str, LigamentDefault] = {d.structure: d for d in [
    LigamentDefault("ACLam", (_F, _T), 820.0, 6, -0.112, atlas_groups=("ACLam",)),
    LigamentDefault("ACLpl", (_F, _T), 820.0, 6, -0.030, atlas_groups=("ACLpl",)),
    LigamentDefault("PCLal", (_F, _T), 900.0, 5, -0.020, atlas_groups=("PCLal",)),
    LigamentDefault("PCLpm", (_F, _T), 300.0, 5, -0.094, atlas_groups=("PCLpm",)),
    LigamentDefault("LCL", (_F, _T), 600.0, 4, 0.060, atlas_groups=("LCL",)),
    LigamentDefault("PFL", (_F, _T), 440.0, 5, -0.076, atlas_groups=("PFL",)),
    LigamentDefault("MCL", (_F, _T), 500.0, 6, 0.047, atlas_groups=("MCLs",)),
    LigamentDefault("dMCL", (_F, _T), 500.0, 5, 0.016, atlas_groups=("MCLd",)),
    LigamentDefault("POL", (_F, _T), 500.0, 5, 0.030, atlas_groups=("MCLp",)),
    LigamentDefault("ALS", (_F, _T), 700.0, 1, 0.0, atlas_groups=(),
                    source="Kennedy et al. 2015 AJSM 43:1606 (20 N/mm) x assumed 35 mm slack length"),
    LigamentDefault("PCAPm", (_F, _T), 500.0, 4, 0.040, atlas_groups=("pCAP",), atlas_side="medial"),
    LigamentDefault("PCAPl", (_F, _T), 500.0, 4, 0.0375, atlas_groups=("pCAP",), atlas_side="lateral"),
    LigamentDefault("PT", (_P, _T), 3000.0, 6, 0.0117, atlas_groups=("PT",), joint="pf"),
    LigamentDefault("QT", (_P, _F), 3000.0, 1, 0.0, atlas_groups=(), joint="pf",
                    source="assumed equal to lenhart2015 PT per-bundle stiffness"),
    LigamentDefault("MPFL", (_F, _P), 150.0, 6, -0.0183, atlas_groups=("mPFL",), joint="pf"),
    LigamentDefault("LPFL", (_F, _P), 150.0, 8, -0.0425, atlas_groups=("lPFL",), joint="pf"),
]}

TF_STRUCTURES = tuple(s for s, d in LIBRARY.items() if d.joint == "tf")
PF_STRUCTURES = tuple(s for s, d in LIBRARY.items() if d.joint == "pf")


def library_default(structure: str, **overrides) -> LigamentDefault:
    """The library entry of ``structure`` with optional field overrides (a specimen's values).

    Raises KneeprepError for an unknown structure or an unknown override field."""
    if structure not in LIBRARY:
        raise KneeprepError(f"ligament library: unknown structure {structure!r}; known: {', '.join(LIBRARY)}")
    try:
        return replace(LIBRARY[structure], **{k: v for k, v in overrides.items() if v is not None})
    except TypeError as e:
        raise KneeprepError(f"ligament library: bad override for {structure}: {e}") from None


# ---------------------------------------------------------------------------
@dataclass
class AtlasBundle:
    """One bundle row of an atlas ligament table (mm, atlas model frame)."""
    bundle: str
    group: str
    body_a: str
    point_a: np.ndarray
    body_b: str
    point_b: np.ndarray
    wrap_objects: str
    stiffness: float
    slack_length: float
    reference_strain: float | None


_TABLE_COLS = ("bundle", "group", "p1_body", "p1_x_mm", "p1_y_mm", "p1_z_mm", "p2_body", "p2_x_mm",
               "p2_y_mm", "p2_z_mm", "wrap_objects", "linear_stiffness_N", "slack_length_mm",
               "simm_reference_strain")


def read_ligament_table(path: str | Path = LENHART2015_TABLE) -> list[AtlasBundle]:
    """Read a ligament table in the lenhart2015 CSV layout (columns above; mm, N per strain).

    Raises KneeprepError naming the file, row and column on a missing column or bad number."""
    path = Path(path)
    if not path.exists():
        raise KneeprepError(f"{path}: ligament table not found")
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    if not rows:
        raise KneeprepError(f"{path}: ligament table is empty")
    missing = [c for c in _TABLE_COLS if c not in rows[0]]
    if missing:
        raise KneeprepError(f"{path}: ligament table lacks column(s) {missing}")
    out, seen = [], set()
    for i, r in enumerate(rows, start=2):
        try:
            pa = np.array([float(r[f"p1_{c}_mm"]) for c in "xyz"])
            pb = np.array([float(r[f"p2_{c}_mm"]) for c in "xyz"])
            k, L0 = float(r["linear_stiffness_N"]), float(r["slack_length_mm"])
            es = r["simm_reference_strain"].strip()
            e_ref = float(es) if es else None
        except ValueError as e:
            raise KneeprepError(f"{path}: line {i} ({r.get('bundle')}): bad number: {e}") from None
        if r["bundle"] in seen:
            raise KneeprepError(f"{path}: line {i}: duplicate bundle name {r['bundle']!r}")
        seen.add(r["bundle"])
        out.append(AtlasBundle(r["bundle"], r["group"], r["p1_body"], pa, r["p2_body"], pb,
                               r["wrap_objects"].strip(), k, L0, e_ref))
    return out


def atlas_bundles_for(structure: str, table: list[AtlasBundle]) -> list[AtlasBundle]:
    """The atlas rows of a library structure, oriented as the library's (body a, body b)."""
    d = library_default(structure)
    rows = [b for b in table if b.group in d.atlas_groups]
    if d.atlas_side is not None:
        def femoral_z(b):
            return b.point_a[2] if b.body_a == "femur" else b.point_b[2]
        rows = [b for b in rows if (femoral_z(b) < 0) == (d.atlas_side == "medial")]
    out = []
    for b in rows:
        if (b.body_a, b.body_b) == d.bodies:
            out.append(b)
        elif (b.body_b, b.body_a) == d.bodies:
            out.append(AtlasBundle(b.bundle, b.group, b.body_b, b.point_b, b.body_a, b.point_a, b.wrap_objects,
                                   b.stiffness, b.slack_length, b.reference_strain))
        else:
            raise KneeprepError(f"atlas bundle {b.bundle}: bodies ({b.body_a}, {b.body_b}) do not match "
                                f"library {structure} bodies {d.bodies}")
    return out


def structure_of_group(group: str, point_a: np.ndarray, body_a: str, point_b: np.ndarray) -> str | None:
    """Library structure of a lenhart2015 group row (None if not a library structure)."""
    for s, d in LIBRARY.items():
        if group in d.atlas_groups:
            if d.atlas_side is None:
                return s
            z = point_a[2] if body_a == "femur" else point_b[2]
            if (z < 0) == (d.atlas_side == "medial"):
                return s
    return None


# ---------------------------------------------------------------------------
def register_bone(atlas_vertices, specimen_vertices, *, initial=None, max_iterations: int = 60,
                  sample: int = 4000, seed: int = 0) -> tuple[np.ndarray, float]:
    """Rigid ICP of an atlas bone surface onto a specimen bone surface.

    Parameters
    ----------
    atlas_vertices : (n, 3) mm, atlas frame.
    specimen_vertices : (m, 3) mm, specimen/model frame.
    initial : (4, 4) optional starting transform; default aligns the centroids and principal
        axes is NOT attempted (bones are assumed roughly pre-aligned, e.g. same anatomical
        convention); centroids are aligned.
    Returns
    -------
    T : (4, 4) atlas -> specimen transform; rms : float RMS closest-point distance [mm].
    """
    from scipy.spatial import cKDTree
    A = np.asarray(atlas_vertices, float)
    B = np.asarray(specimen_vertices, float)
    rng = np.random.default_rng(seed)
    if len(A) > sample:
        A = A[rng.choice(len(A), sample, replace=False)]
    tree = cKDTree(B)
    T = np.eye(4)
    if initial is not None:
        T = np.asarray(initial, float).copy()
    else:
        T[:3, 3] = B.mean(axis=0) - A.mean(axis=0)
    prev = np.inf
    rms = np.inf
    for _ in range(max_iterations):
        X = A @ T[:3, :3].T + T[:3, 3]
        d, idx = tree.query(X)
        keep = d <= np.percentile(d, 90)  # trim outliers (partial overlap)
        P, Q = X[keep], B[idx[keep]]
        pc, qc = P.mean(axis=0), Q.mean(axis=0)
        U, _, Vt = np.linalg.svd((P - pc).T @ (Q - qc))
        D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
        R = Vt.T @ D @ U.T
        step = np.eye(4)
        step[:3, :3] = R
        step[:3, 3] = qc - R @ pc
        T = step @ T
        rms = float(np.sqrt(np.mean(d[keep] ** 2)))
        if abs(prev - rms) < 1e-6:
            break
        prev = rms
    return T, rms

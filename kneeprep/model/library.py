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
def crop_caps(surface, *, axes=None, band: float = 0.5, angle_tol_deg: float = 5.0, min_area: float = 150.0,
              margin: float = 2.0) -> np.ndarray:
    """Vertices on the flat caps where a surface was cut by an image field of view.

    A bone segmented from an image that crops it gets a flat lid on the boundary plane of the
    grid; those vertices are not bone surface and must not take part in a registration.  A cap is
    found at an extreme of the surface along each of ``axes`` (the image grid axes; default the
    model-frame axes): the faces within ``band`` of the extreme whose normal is within
    ``angle_tol_deg`` of that axis must cover at least ``min_area``.  A natural bone end is curved,
    so its extreme band is a small patch (a sphere of radius 40 mm gives 2 pi R band = 126 mm^2 at
    0.5 mm), far below the 300-1200 mm^2 of a cut shaft.

    Parameters
    ----------
    surface : TriSurface (vertices (n, 3) mm, faces (m, 3)).
    axes : (3, 3) columns = grid directions in the model frame, or None (identity).
    band, margin : mm; vertices within ``margin`` of a cap plane are flagged (the cap's rounded rim).
    Returns
    -------
    (n,) bool mask of cap vertices (all False when no cap is found).
    """
    v = np.asarray(surface.vertices, float)
    f = np.asarray(surface.faces, dtype=np.int64)
    A = np.eye(3) if axes is None else np.asarray(axes, float)
    tri = v[f]
    cr = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area2 = np.linalg.norm(cr, axis=1)
    ok = area2 > 0
    nrm = np.zeros_like(cr)
    nrm[ok] = cr[ok] / area2[ok, None]
    cen = tri.mean(axis=1)
    cos_tol = np.cos(np.radians(angle_tol_deg))
    mask = np.zeros(len(v), bool)
    for k in range(3):
        a = A[:, k] / np.linalg.norm(A[:, k])
        pv, pc, na = v @ a, cen @ a, nrm @ a
        for sgn, ext in ((1.0, pv.max()), (-1.0, pv.min())):
            flat = (sgn * (pc - ext) > -band) & (sgn * na > cos_tol)
            if 0.5 * area2[flat].sum() >= min_area:
                mask |= sgn * (pv - ext) > -margin
    return mask


def register_bone(atlas_vertices, specimen_vertices, *, initial=None, max_iterations: int = 60,
                  sample: int = 4000, seed: int = 0, specimen_exclude=None, trim: float = 0.9,
                  tolerance: float = 1e-7) -> tuple[np.ndarray, float]:
    """Rigid trimmed ICP of an atlas bone surface onto a specimen bone surface.

    Each iteration pairs every (sampled) atlas point with its closest specimen vertex, drops the
    pairs whose specimen vertex is excluded (``specimen_exclude``: the crop caps of a bone cut by
    the field of view, so the part of the atlas beyond the cut pairs with nothing - the
    boundary-rejection rule of Turk & Levoy 1994, SIGGRAPH, "Zippered polygon meshes"), keeps the
    ``trim`` fraction of the rest with the smallest distances (partial overlap), and solves the
    best rigid motion of the pairs in closed form (SVD, Arun et al. 1987).

    Parameters
    ----------
    atlas_vertices : (n, 3) mm, atlas frame.
    specimen_vertices : (m, 3) mm, specimen/model frame.
    initial : (4, 4) optional starting transform atlas -> specimen; default aligns the centroids.
    specimen_exclude : (m,) bool, optional; specimen vertices that may not be matched.
    trim : fraction of the remaining pairs kept (by distance).
    tolerance : relative change of the RMS at which the iteration stops.

    Returns
    -------
    T : (4, 4) atlas -> specimen transform; rms : float RMS distance of the kept pairs [mm].
    """
    from scipy.spatial import cKDTree
    A = np.asarray(atlas_vertices, float)
    B = np.asarray(specimen_vertices, float)
    if specimen_exclude is not None:
        B = B[~np.asarray(specimen_exclude, bool)]
    if len(B) < 3 or len(A) < 3:
        raise KneeprepError("register_bone: fewer than 3 usable points")
    rng = np.random.default_rng(seed)
    if len(A) > sample:
        A = A[rng.choice(len(A), sample, replace=False)]
    tree = cKDTree(B)
    T = np.eye(4)
    if initial is not None:
        T = np.asarray(initial, float).copy()
    else:
        T[:3, 3] = B.mean(axis=0) - A.mean(axis=0)
    excl_tree = None
    if specimen_exclude is not None and np.any(specimen_exclude):
        excl_tree = cKDTree(np.asarray(specimen_vertices, float)[np.asarray(specimen_exclude, bool)])
    prev = np.inf
    rms = np.inf
    for _ in range(max_iterations):
        X = A @ T[:3, :3].T + T[:3, 3]
        d, idx = tree.query(X)
        use = np.ones(len(X), bool)
        if excl_tree is not None:  # an atlas point nearer to a cap than to real bone lies beyond the cut
            de, _ = excl_tree.query(X)
            use = d <= de
        if use.sum() < 3:
            raise KneeprepError("register_bone: no atlas point overlaps the specimen bone")
        thr = np.quantile(d[use], trim)
        keep = use & (d <= thr)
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
        if abs(prev - rms) <= tolerance * max(rms, 1e-3):
            break
        prev = rms
    return T, rms


def overlap_score(T, atlas_vertices, specimen_vertices, specimen_exclude=None, clip: float = 5.0) -> float:
    """Two-way truncated fit error of an atlas -> specimen transform [mm^2] (lower is better).

    Mean of min(d, clip)^2 over the atlas points that face real specimen bone (not a crop cap)
    and over the specimen's non-cap vertices against the moved atlas.  Unlike the RMS of the
    pairs an ICP kept, it cannot be lowered by fitting only a part of either bone: points left
    without a partner cost clip^2."""
    from scipy.spatial import cKDTree
    A = np.asarray(atlas_vertices, float) @ T[:3, :3].T + T[:3, 3]
    B = np.asarray(specimen_vertices, float)
    ex = np.zeros(len(B), bool) if specimen_exclude is None else np.asarray(specimen_exclude, bool)
    d, idx = cKDTree(B).query(A)
    use = ~ex[idx]
    s_a = np.mean(np.minimum(d[use], clip) ** 2) if use.any() else clip ** 2
    d2, _ = cKDTree(A).query(B[~ex])
    s_b = np.mean(np.minimum(d2, clip) ** 2) if len(d2) else clip ** 2
    return float(0.5 * (s_a + s_b))


# ---------------------------------------------------------------------------
#: anatomical (x anterior, y superior, z right) -> LPS for a supine, extended knee scan
_ANAT_TO_LPS = np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


def _candidates(A: np.ndarray, B: np.ndarray, mirror: bool) -> list[np.ndarray]:
    """Initial atlas -> specimen rotations: identity, anatomical->LPS, principal-axis matches."""
    Mz = np.diag([1.0, 1.0, -1.0]) if mirror else np.eye(3)
    out = [np.eye(3) @ Mz, _ANAT_TO_LPS @ Mz]
    ua = np.linalg.svd(A - A.mean(0), full_matrices=False)[2]
    ub = np.linalg.svd(B - B.mean(0), full_matrices=False)[2]
    want = -1.0 if mirror else 1.0
    for sx in (1, -1):
        for sy in (1, -1):
            S = np.diag([sx, sy, 1.0])
            R = ub.T @ S @ ua
            if np.sign(np.linalg.det(R)) != want:
                R = ub.T @ np.diag([sx, sy, -1.0]) @ ua
            out.append(R)
    return out


def register_bone_robust(atlas_vertices, specimen_vertices, mirror: bool = False, *, specimen_exclude=None,
                         atlas_exclude=None, rotations=None, shifts=(-20.0, 0.0, 20.0)) -> tuple[np.ndarray, float]:
    """ICP from several starts; the start whose converged fit has the lowest
    :func:`overlap_score` wins.

    Starts: the rotations of :func:`_candidates` (identity, anatomical -> LPS, principal axes)
    plus ``rotations`` (e.g. from landmark frames), each with the centroids aligned and then
    shifted by ``shifts`` [mm] along the atlas long axis (y) carried by the rotation (a bone cropped
    by the field of view has its centroid off the atlas's).  ``mirror``: the specimen is the other
    side (left vs the right atlas): the result includes the reflection z -> -z of the atlas.
    ``specimen_exclude`` / ``atlas_exclude``: (n,) bool masks of crop-cap vertices (see
    :func:`crop_caps`) left out of the matching.

    Returns
    -------
    T : (4, 4) atlas -> specimen; rms : RMS of the final ICP's kept pairs [mm].
    """
    A = np.asarray(atlas_vertices, float)
    if atlas_exclude is not None:
        A = A[~np.asarray(atlas_exclude, bool)]
    B = np.asarray(specimen_vertices, float)
    Bk = B if specimen_exclude is None else B[~np.asarray(specimen_exclude, bool)]
    starts = list(_candidates(A, Bk, mirror)) + [np.asarray(R, float) for R in (rotations or [])]
    rng = np.random.default_rng(1)
    A_s = A[rng.choice(len(A), min(len(A), 1500), replace=False)]
    B_s_idx = rng.choice(len(B), min(len(B), 3000), replace=False)
    B_s = B[B_s_idx]
    ex_s = None if specimen_exclude is None else np.asarray(specimen_exclude, bool)[B_s_idx]
    best = (None, np.inf)
    for R in starts:  # short coarse runs pick the start
        for sh in shifts:
            T0 = np.eye(4)
            T0[:3, :3] = R
            T0[:3, 3] = Bk.mean(0) - R @ A.mean(0) + sh * R[:, 1]
            T, _ = register_bone(A_s, B, initial=T0, max_iterations=20, sample=800, specimen_exclude=specimen_exclude,
                                 tolerance=1e-4)
            s = overlap_score(T, A_s, B_s, ex_s)
            if s < best[1]:
                best = (T, s)
    return register_bone(A, B, initial=best[0], specimen_exclude=specimen_exclude)


_LENHART_BONES = {"femur": "femur_subchondral_bone.stl", "tibia": "tibia.stl", "patella": "patella.stl"}


def lenhart2015_atlas_bones() -> dict:
    """Atlas bone surfaces (TriSurface, mm, atlas frame) of the shipped lenhart2015 knee."""
    from .assemble import LENHART2015_DIR, read_stl
    return {b: read_stl(LENHART2015_DIR / "surfaces" / f) for b, f in _LENHART_BONES.items()}


class AtlasRegistration:
    """Lazy, cached atlas -> specimen rigid registrations per bone (ICP on the bone surfaces).

    Crop caps (:func:`crop_caps`) of both surfaces are left out of the matching, so a bone cut by
    the image field of view is matched only where the two bones overlap.  ``frames``: optional
    body -> (4, 4) specimen anatomical frame (e.g. from landmarks); its rotation, applied to the
    atlas's own frame (identity for lenhart2015), is one more ICP start.  ``info`` records, per
    bone, the cap vertex counts and the overlap score of the result."""

    def __init__(self, bones: dict, side: str, atlas_surfaces: dict | None = None, frames: dict | None = None):
        self.bones, self.mirror = bones, side == "left"
        self._atlas = atlas_surfaces
        self.frames = dict(frames or {})
        self.done: dict[str, tuple[np.ndarray, float]] = {}
        self.info: dict[str, dict] = {}

    def __call__(self, body: str) -> tuple[np.ndarray, float]:
        if body not in self.done:
            if self._atlas is None:
                self._atlas = lenhart2015_atlas_bones()
            if body not in self._atlas:
                raise KneeprepError(f"atlas mapping: atlas has no {body} surface")
            if body not in self.bones:
                raise KneeprepError(f"atlas mapping: the specimen has no {body} bone surface")
            atlas, spec = self._atlas[body], self.bones[body]
            ex_a, ex_s = crop_caps(atlas), crop_caps(spec)
            rots = []
            if body in self.frames:
                R = np.asarray(self.frames[body], float)[:3, :3]
                rots.append(R @ np.diag([1.0, 1.0, -1.0]) if self.mirror else R)
            T, rms = register_bone_robust(atlas.vertices, spec.vertices, mirror=self.mirror, specimen_exclude=ex_s,
                                          atlas_exclude=ex_a, rotations=rots)
            self.done[body] = (T, rms)
            self.info[body] = {"rms_mm": rms, "specimen_cap_vertices": int(ex_s.sum()),
                               "atlas_cap_vertices": int(ex_a.sum()),
                               "overlap_score_mm2": overlap_score(T, np.asarray(atlas.vertices)[~ex_a], spec.vertices, ex_s)}
        return self.done[body]


def _join(surfaces):
    """One TriSurface of several (vertices stacked, faces re-indexed)."""
    from .model import TriSurface
    if len(surfaces) == 1:
        return surfaces[0]
    off = np.cumsum([0] + [len(x.vertices) for x in surfaces[:-1]])
    return TriSurface(np.vstack([x.vertices for x in surfaces]),
                      np.vstack([np.asarray(x.faces) + o for x, o in zip(surfaces, off)]))


def ligament_springs(model, lig, landmarks, *, side: str = "right", atlas_surfaces: dict | None = None,
                     atlas_table=None, registration: AtlasRegistration | None = None):
    """Springs of every selected library structure from digitized landmarks or the atlas.

    Parameters
    ----------
    model : Model with rigid bodies whose ``bone`` surfaces are in the model frame.
    lig : LigamentsParams.  landmarks : Landmarks in the model frame or None.
    side : specimen side (the atlas is a right knee; left specimens get a mirrored atlas).
    atlas_surfaces : atlas bones (default lenhart2015); atlas_table : path (default lig.table or
        the bundled lenhart2015 table).

    Returns
    -------
    springs, snaps (spring name -> {snap_a_mm, snap_b_mm, source}), skipped (list of dicts).
    """
    from .landmarks import closest_points, snap_to_bone
    from .ligaments import distribute_fibers, make_bundles
    bones = {b.name: b.surfaces["bone"] for b in model.bodies if "bone" in b.surfaces}
    # attachment surfaces: the bone plus the other bones the body carries (the fibula on the tibia
    # body: LCL and PFL insert on the fibular head)
    attach = {b.name: _join([b.surfaces[k] for k in ("bone", "fibula") if k in b.surfaces])
              for b in model.bodies if "bone" in b.surfaces}
    explicit = lig.structures is not None
    structures = list(lig.structures) if explicit else [s for s in LIBRARY if s not in ("ALS", "QT")] + ["ALS", "QT"]
    dup = sorted({s for s in structures if structures.count(s) > 1})
    if dup:
        raise KneeprepError(f"ligaments.structures: duplicate structure name(s) {dup}")
    for s in structures:
        if s not in LIBRARY:
            raise KneeprepError(f"ligaments.structures: unknown structure {s!r}; known: {', '.join(LIBRARY)}")
    for s in lig.overrides:
        if s not in LIBRARY:
            raise KneeprepError(f"ligaments.overrides: unknown structure {s!r}; known: {', '.join(LIBRARY)}")
    table = None
    reg = registration or AtlasRegistration(bones, side, atlas_surfaces)
    springs, snaps, skipped = [], {}, []
    for s in structures:
        ov = lig.overrides.get(s)
        ovd = ov.model_dump(exclude_none=True) if ov else {}
        d = library_default(s, **{k: v for k, v in ovd.items() if k in ("stiffness", "n_bundles", "linear_strain",
                                                                       "reference_strain")})
        if "linear_strain" not in ovd:
            d = replace(d, linear_strain=lig.linear_strain)
        ba, bb = d.bodies
        if ba not in bones or bb not in bones:
            skipped.append({"structure": s, "reason": f"body {ba if ba not in bones else bb} not in the model"})
            continue
        ra = landmarks.region(f"{s}_{ba}") if landmarks is not None else None
        rb = landmarks.region(f"{s}_{bb}") if landmarks is not None else None
        damping = ovd.get("damping", lig.damping)
        if ra is not None and rb is not None:
            moved_a = moved_b = np.zeros(d.n_bundles)
            if lig.snap:  # check and snap every digitized point, then the fibers spread between them
                ra, raw_a = snap_to_bone(ra, ba, attach, max_distance=lig.snap_max_distance,
                                         names=landmarks.region_names(f"{s}_{ba}"))
                rb, raw_b = snap_to_bone(rb, bb, attach, max_distance=lig.snap_max_distance,
                                         names=landmarks.region_names(f"{s}_{bb}"))
            pa, pb = distribute_fibers(ra, rb, d.n_bundles)
            if lig.snap:
                pa, fa = snap_to_bone(pa, ba, attach, max_distance=np.inf, check_other=False)
                pb, fb = snap_to_bone(pb, bb, attach, max_distance=np.inf, check_other=False)
                moved_a = np.full(len(pa), raw_a.max()) + fa
                moved_b = np.full(len(pb), raw_b.max()) + fb
            kw = {"slack_length": ovd["slack_length"]} if "slack_length" in ovd else {"reference_strain": d.reference_strain}
            new = make_bundles(s, ba, pa, bb, pb, stiffness=d.stiffness, linear_strain=d.linear_strain, damping=damping,
                               min_length=lig.min_length, **kw)
            for i, sp in enumerate(new):
                snaps[sp.name] = {"snap_a_mm": float(moved_a[i]), "snap_b_mm": float(moved_b[i]), "source": "landmarks"}
            springs += new
            continue
        if ra is not None or rb is not None:
            raise KneeprepError(f"ligament {s}: landmarks give only one attachment "
                                f"({s}_{ba if ra is not None else bb}); expected both {s}_{ba} and {s}_{bb}")
        if not lig.atlas or not d.atlas_groups:
            if explicit:
                raise KneeprepError(f"ligament {s}: no landmarks named {s}_{ba} / {s}_{bb} and no atlas attachments "
                                    f"({'atlas disabled' if not lig.atlas else 'not in the atlas'})")
            skipped.append({"structure": s, "reason": "no landmarks and no atlas attachment"})
            continue
        if table is None:
            table = read_ligament_table(atlas_table or lig.table or LENHART2015_TABLE)
        rows = atlas_bundles_for(s, table)
        (Ta, rms_a), (Tb, rms_b) = reg(ba), reg(bb)
        pa = np.array([Ta[:3, :3] @ r.point_a + Ta[:3, 3] for r in rows])
        pb = np.array([Tb[:3, :3] @ r.point_b + Tb[:3, 3] for r in rows])
        e_ref = [r.reference_strain if r.reference_strain is not None else d.reference_strain for r in rows]
        if "reference_strain" in ovd:
            e_ref = ovd["reference_strain"]
        kw = {"slack_length": ovd["slack_length"]} if "slack_length" in ovd else {"reference_strain": e_ref}
        poses = None
        if lig.atlas_reference_pose:
            # the atlas strains hold in the atlas's reference joint pose: put every bone where the
            # femur's registration carries the atlas (pose_b = T_femur inv(T_b); femur unmoved)
            Tf = reg("femur")[0]
            poses = {b: Tf @ np.linalg.inv(reg(b)[0]) for b in (ba, bb) if b != "femur"}
        new = make_bundles(s, ba, pa, bb, pb, stiffness=d.stiffness, linear_strain=d.linear_strain, damping=damping,
                           estimated=True, names=[r.bundle for r in rows], min_length=lig.min_length,
                           reference_poses=poses, **kw)
        _, da = closest_points(attach[ba], pa)
        _, db = closest_points(attach[bb], pb)
        for i, sp in enumerate(new):
            snaps[sp.name] = {"bone_distance_a_mm": float(da[i]), "bone_distance_b_mm": float(db[i]),
                              "source": "atlas", "icp_rms_a_mm": rms_a, "icp_rms_b_mm": rms_b}
        springs += new
    return springs, snaps, skipped

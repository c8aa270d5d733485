"""Model assembly: rigid bones with cartilage surfaces, ligament springs, menisci, contact and
materials into a base :class:`~kneeprep.model.model.Model` (no load case), and the deck stage
(conditions x load cases -> decks).

Entry points
------------
build_model(surfaces, ...) -> Model                 in memory, from surfaces (+ landmarks, meshes)
build_lenhart2015_model(menisci=False) -> Model      the shipped lenhart2015 knee
run_assemble(spec, layout, out_dir) -> dict          assemble stage (model.kdeck + report)
run_decks(spec_or_kdeck, layout_or_cases, ...)       deck stage (<condition>/<case>/<case>.kdeck, .inp)
"""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from ..errors import KneeprepError
from . import contact as _contact
from .library import LIBRARY, read_ligament_table, structure_of_group
from .ligaments import make_bundles, spring_length
from .model import Material, Model, RigidBody, Spring, TriSurface
from .params import ContactParams, LigamentsParams, MaterialsParams, MenisciParams

REPO_ROOT = Path(__file__).resolve().parents[2]
LENHART2015_DIR = REPO_ROOT / "sample_images" / "lenhart2015"
#: patella_r origin in the model frame (default pf_tx, pf_ty, pf_tz of lenhart2015.osim) [mm]
LENHART2015_PATELLA_OFFSET = np.array([53.0, 5.0, 4.0])

#: Which rigid body owns each structure's surface (the structure name is the surface name;
#: a bone's own surface is called "bone").
SURFACE_OWNER = {
    "femur": "femur", "tibia": "tibia", "patella": "patella", "fibula": "tibia",
    "femoral_cartilage": "femur", "medial_tibial_cartilage": "tibia",
    "lateral_tibial_cartilage": "tibia", "patellar_cartilage": "patella",
}
BONE_BODIES = ("femur", "tibia", "patella")


def read_stl(path: str | Path, scale: float = 1.0) -> TriSurface:
    """Read a surface file (STL/PLY/OBJ/VTP via trimesh) into a TriSurface [mm] (x ``scale``)."""
    import trimesh
    path = Path(path)
    if not path.exists():
        raise KneeprepError(f"{path}: surface file not found")
    m = trimesh.load(path, force="mesh", process=True)
    if len(m.faces) == 0:
        raise KneeprepError(f"{path}: surface has no triangles")
    return TriSurface(np.asarray(m.vertices, float) * scale, np.asarray(m.faces, dtype=np.int64))


def _bodies(surfaces: dict[str, TriSurface], mats: MaterialsParams, side: str) -> list[RigidBody]:
    bodies = []
    for name in BONE_BODIES:
        owned = {s: surf for s, surf in surfaces.items() if SURFACE_OWNER.get(s) == name}
        if name not in owned:
            if name == "patella" and not owned:
                continue
            raise KneeprepError(f"assemble: no surface for bone {name!r} (got {sorted(surfaces)})")
        surf = {("bone" if s == name else s): v for s, v in owned.items()}
        bone_parts = [surf["bone"]] + ([surf["fibula"]] if "fibula" in surf else [])
        mp = _contact.mass_properties(bone_parts, mats.bone_density)
        bodies.append(RigidBody(name=name, mass=mp["mass"], com=mp["com"], inertia=mp["inertia"], surfaces=surf,
                                anatomical_frame=np.eye(4), fixed=(name == mats.fixed_body)))
    return bodies


#: landmark names (with accepted aliases) of the femoral and tibial anatomical frames
_FRAME_LANDMARKS = {"femur": (("femur_medial_epicondyle",), ("femur_lateral_epicondyle",),
                              ("femur_proximal", "femur_shaft")),
                    "tibia": (("tibia_medial_plateau", "tibia_plateau_medial"),
                              ("tibia_lateral_plateau", "tibia_plateau_lateral"),
                              ("tibia_distal", "tibia_shaft"))}


def _pick(landmarks, aliases):
    if landmarks is None:
        return None
    for n in aliases:
        if n in landmarks:
            return n
    return None


def _frame_from_points(medial, lateral, proximal_or_distal, side: str, distal: bool) -> np.ndarray:
    """Anatomical frame (x anterior, y superior, z = x cross y) from a medial/lateral pair and a
    point on the long axis (proximal for the femur, distal for the tibia); origin = ML midpoint."""
    o = 0.5 * (np.asarray(medial, float) + np.asarray(lateral, float))
    ml = np.asarray(lateral, float) - np.asarray(medial, float)
    z = ml if side == "right" else -ml          # z = right side of the body
    y = (o - proximal_or_distal) if distal else (proximal_or_distal - o)
    z = z / np.linalg.norm(z)
    y = y - np.dot(y, z) * z
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    F = np.eye(4)
    F[:3, 0], F[:3, 1], F[:3, 2], F[:3, 3] = x, y, np.cross(x, y), o
    return F


def anatomical_frames(model: Model, side: str, mode: str, landmarks=None, registration=None) -> dict:
    """Set each bone's ``anatomical_frame`` (and ``frames['femoral_flexion_axis']`` from the
    epicondyles) in place; returns {body: source}.

    mode: identity | landmarks | atlas | auto (landmarks where all three points are given, else
    atlas).  From the atlas: the lenhart2015 bone frame (identity in the atlas) carried by the
    ICP transform (mirrored atlas for a left knee: x, y carried, z = x cross y)."""
    out = {}
    for b in model.bodies:
        aliases = _FRAME_LANDMARKS.get(b.name)
        names = [_pick(landmarks, a) for a in aliases] if aliases else None
        have = names is not None and all(n is not None for n in names)
        if mode == "identity":
            out[b.name] = "identity"
            continue
        if mode == "landmarks" and aliases is not None and not have:
            raise KneeprepError(f"materials.anatomical_frames = landmarks: need landmarks "
                                f"{', '.join(' or '.join(a) for a in aliases)}")
        if have and mode in ("landmarks", "auto"):
            p = [landmarks.get(n) for n in names]
            b.anatomical_frame = _frame_from_points(p[0], p[1], p[2], side, distal=(b.name == "tibia"))
            out[b.name] = "landmarks"
            if b.name == "femur":
                axis = p[1] - p[0]
                model.frames["femoral_flexion_axis"] = np.vstack([0.5 * (p[0] + p[1]), axis / np.linalg.norm(axis)])
            continue
        if mode == "landmarks":
            out[b.name] = "identity"
            continue
        T, rms = registration(b.name)
        R = T[:3, :3]
        F = np.eye(4)
        x, y = R[:, 0] / np.linalg.norm(R[:, 0]), R[:, 1] / np.linalg.norm(R[:, 1])
        F[:3, 0], F[:3, 1], F[:3, 2], F[:3, 3] = x, y, np.cross(x, y), T[:3, 3]
        b.anatomical_frame = F
        out[b.name] = f"atlas (ICP rms {rms:.2f} mm)"
    for b in model.bodies:
        model.frames[f"anatomical_{b.name}"] = b.anatomical_frame.copy()
    return out


def _check_unique(model: Model) -> None:
    for kind, items in (("body", model.bodies + model.hex_bodies), ("material", model.materials),
                        ("spring", model.springs), ("contact pair", model.contacts)):
        names = [x.name for x in items]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise KneeprepError(f"assemble: duplicate {kind} name(s) {dup}")


def bone_with_cartilage(bone: TriSurface, cartilage: TriSurface) -> TriSurface:
    """The closed surface of bone and cartilage together (boolean union, manifold3d) [mm].

    A cartilage layer segmented from an image is a closed shell about 2 mm thick.  As a rigid
    contact master its signed distance changes sign half-way through the layer, so a slave
    pressed more than about 1 mm into it is pushed out through the far side (seen on the sample
    knee under an 8 N m internal torque: 350 N of medial contact, 1.1 mm overclosure, then the
    tibia passed through the femoral cartilage).  Bone + cartilage is one solid whose outer
    surface is the articular surface, so overclosure is measured from it however deep."""
    import trimesh
    u = trimesh.boolean.union([trimesh.Trimesh(bone.vertices, bone.faces, process=True),
                               trimesh.Trimesh(cartilage.vertices, cartilage.faces, process=True)], engine="manifold")
    if len(u.faces) == 0 or not u.is_watertight:
        raise KneeprepError("assemble: the union of bone and cartilage surfaces is empty or not closed")
    return TriSurface(np.asarray(u.vertices, float), np.asarray(u.faces, dtype=np.int64))


def _watertight(surface: TriSurface) -> bool:
    import trimesh
    return bool(trimesh.Trimesh(surface.vertices, surface.faces, process=True).is_watertight)


def solid_contact_masters(model: Model) -> dict:
    """Replace every contact master that is a closed cartilage shell on a bone by the closed
    bone + cartilage surface (:func:`bone_with_cartilage`, stored on the body as
    ``<cartilage>_on_bone``).  Open cartilage sheets (lenhart2015: articular surface only) are
    left as they are.  Returns {pair name: master surface used}."""
    out, made = {}, {}
    for i, c in enumerate(model.contacts):
        body_name, surf = c.master
        body = model.body(body_name)
        if not surf.endswith("cartilage") or "bone" not in body.surfaces or surf not in body.surfaces:
            out[c.name] = surf
            continue
        key = (body_name, surf)
        if key not in made:
            made[key] = None
            if _watertight(body.surfaces[surf]):
                body.surfaces[f"{surf}_on_bone"] = bone_with_cartilage(body.surfaces["bone"], body.surfaces[surf])
                made[key] = f"{surf}_on_bone"
        if made[key] is not None:
            model.contacts[i] = replace(c, master=(body_name, made[key]))
        out[c.name] = made[key] or surf
    return out


def springs_from_table(table_path, lig: LigamentsParams, structures: list[str] | None = None) -> tuple[list[Spring], list[dict]]:
    """One spring per table row (the table is the specimen's own set, model frame, mm).

    Slack length from the table (``slack_from='table'``) or from the reference-strain column.
    Rows whose group is not a library structure are skipped and reported."""
    rows = read_ligament_table(table_path)
    for name in list(structures or []) + list(lig.overrides):
        if name not in LIBRARY:
            raise KneeprepError(f"ligaments: unknown structure {name!r}; known: {', '.join(LIBRARY)}")
    springs, skipped = [], []
    for r in rows:
        s = structure_of_group(r.group, r.point_a, r.body_a, r.point_b)
        if s is None or (structures is not None and s not in structures):
            skipped.append({"bundle": r.bundle, "group": r.group, "reason": "not a selected library structure"})
            continue
        d = LIBRARY[s]
        ov = lig.overrides.get(s)
        k = ov.stiffness if ov and ov.stiffness else r.stiffness
        e_l = (ov.linear_strain if ov and ov.linear_strain else lig.linear_strain)
        damp = ov.damping if ov and ov.damping is not None else lig.damping
        kw = {"slack_length": r.slack_length} if lig.slack_from == "table" else {"reference_strain": r.reference_strain}
        # orient as the library (body a, body b)
        if (r.body_a, r.body_b) == d.bodies:
            a, pa, b, pb = r.body_a, r.point_a, r.body_b, r.point_b
        else:
            a, pa, b, pb = r.body_b, r.point_b, r.body_a, r.point_a
        springs += make_bundles(s, a, pa, b, pb, stiffness=k, linear_strain=e_l, damping=damp,
                                names=[r.bundle], min_length=lig.min_length, **kw)
    return springs, skipped


def build_model(surfaces: dict[str, TriSurface], *, name: str = "knee", side: str = "right",
                ligaments: LigamentsParams | None = None, contact: ContactParams | None = None,
                materials: MaterialsParams | None = None, menisci: MenisciParams | None = None,
                landmarks=None, hex_meshes: dict[str, Path] | None = None,
                atlas_surfaces: dict[str, TriSurface] | None = None) -> tuple[Model, dict]:
    """Assemble the base model (no load case).

    Parameters
    ----------
    surfaces : structure name -> TriSurface [mm, model frame]; needs femur, tibia (patella and
        fibula optional); cartilage surfaces named as kneeprep.structures.
    side : "right" or "left".
    ligaments, contact, materials, menisci : parameter sections (defaults if None).
    landmarks : :class:`kneeprep.model.landmarks.Landmarks` in the model frame, or None.
    hex_meshes : meniscus name -> .vtu path from the mesh stage (needed when menisci.enabled).
    atlas_surfaces : bone surfaces of the atlas for ICP (default: the shipped lenhart2015 bones).

    Returns
    -------
    (Model, report dict): the report lists every spring with its reference length, slack
    length, reference strain, estimated flag and attachment snap distances.
    """
    from .library import ligament_springs
    lig = ligaments or LigamentsParams()
    con = contact or ContactParams()
    mats = materials or MaterialsParams()
    men = menisci or MenisciParams(enabled=False)
    if side not in ("right", "left"):
        raise KneeprepError(f"assemble: side must be 'right' or 'left', got {side!r}")
    bodies = _bodies(surfaces, mats, side)
    model = Model(name=name, bodies=bodies)
    model.materials.append(Material("bone_rigid", "rigid", mats.bone_density))
    report: dict = {"side": side, "springs": [], "skipped": [], "menisci": {}, "bodies": {}}
    for b in bodies:
        report["bodies"][b.name] = {"mass_tonne": b.mass, "com_mm": b.com, "fixed": b.fixed,
                                    "surfaces": {k: int(len(v.faces)) for k, v in b.surfaces.items()}}
    from .library import AtlasRegistration
    reg = AtlasRegistration({b.name: b.surfaces["bone"] for b in bodies}, side, atlas_surfaces)
    report["anatomical_frames"] = anatomical_frames(model, side, mats.anatomical_frames, landmarks, reg)
    # landmark frames give the atlas ICP one more start (a cropped bone's principal axes mislead)
    reg.frames.update({b.name: b.anatomical_frame for b in bodies if report["anatomical_frames"][b.name] == "landmarks"})
    for bname, F in mats.frames.items():
        F = np.asarray(F, float)
        if F.shape != (4, 4) or not np.allclose(F[:3, :3].T @ F[:3, :3], np.eye(3), atol=1e-6):
            raise KneeprepError(f"materials.frames.{bname}: expected a 4x4 rigid transform")
        model.body(bname).anatomical_frame = F
        model.frames[f"anatomical_{bname}"] = F.copy()
        report["anatomical_frames"][bname] = "materials.frames"
    if lig.source == "table":
        if lig.table is None:
            raise KneeprepError("ligaments.source = table needs ligaments.table")
        springs, skipped = springs_from_table(lig.table, lig, lig.structures)
        snaps = {}
        report["skipped"] = skipped
    else:
        springs, snaps, skipped = ligament_springs(model, lig, landmarks, side=side, atlas_surfaces=atlas_surfaces,
                                                   registration=reg)
        report["skipped"] = skipped
    report["atlas_registration"] = {b: {"T": T, "rms_mm": r, **reg.info.get(b, {})} for b, (T, r) in reg.done.items()}
    present = {b.name for b in bodies}
    springs = [s for s in springs if s.a.body in present and s.b.body in present]
    model.springs.extend(springs)
    if men.enabled:
        from .menisci import add_menisci
        report["menisci"] = add_menisci(model, men, hex_meshes or {}, con, landmarks=landmarks)
    model.contacts.extend(_contact.cartilage_pairs(bodies, con))
    report["contact_masters"] = solid_contact_masters(model)
    _check_unique(model)
    for s in model.springs:
        L = spring_length(s)
        row = {"name": s.name, "structure": s.structure, "law": s.law, "a_body": s.a.body, "b_body": s.b.body,
               "length_ref_mm": L, "slack_length_mm": s.slack_length,
               "strain_ref": (L / s.slack_length - 1.0) if s.law == "blankevoort" else None,
               "stiffness": s.stiffness, "linear_strain": s.linear_strain, "estimated": s.estimated}
        row.update(snaps.get(s.name, {}))
        report["springs"].append(row)
    model.meta.update({"side": side, "specimen": name, "frame": "model frame (specimen frame, mm)",
                       "ligament_source": lig.source})
    return model, report


def lenhart2015_surfaces(root: str | Path = LENHART2015_DIR) -> dict[str, TriSurface]:
    """The shipped lenhart2015 surfaces keyed by kneeprep structure name (mm, model frame).
    The femur 'bone' is the subchondral-bone sheet (no closed femur exists for this subject)."""
    root = Path(root)
    files = {"femur": "femur_subchondral_bone.stl", "tibia": "tibia.stl", "patella": "patella.stl",
             "fibula": "fibula.stl", "femoral_cartilage": "femoral_cartilage.stl",
             "medial_tibial_cartilage": "medial_tibial_cartilage.stl",
             "lateral_tibial_cartilage": "lateral_tibial_cartilage.stl",
             "patellar_cartilage": "patellar_cartilage.stl"}
    return {k: read_stl(root / "surfaces" / f) for k, f in files.items()}


def build_lenhart2015_model(menisci: bool = False, patella: bool = True, contact: ContactParams | None = None,
                            ligaments: LigamentsParams | None = None, hex_meshes: dict[str, Path] | None = None,
                            root: str | Path = LENHART2015_DIR) -> Model:
    """The lenhart2015 knee: rigid femur (fixed), tibia (+fibula) and patella with cartilage
    surfaces, one Blankevoort spring per ligament-table bundle (slack lengths from the table),
    cartilage contact pairs (TF medial, TF lateral, PF); menisci optional: deformable hex bodies
    from ``hex_meshes`` (meniscus name -> .vtu or HexBody), by default the shipped mesh-stage
    meshes ``<root>/meshes/{medial,lateral}_meniscus.vtu`` (sample_images/lenhart2015/make_meshes.py).

    ``patella=False`` drops the patella and the PF structures (a TF-only model)."""
    root = Path(root)
    if menisci and hex_meshes is None:
        hex_meshes = {m: root / "meshes" / f"{m}.vtu" for m in ("medial_meniscus", "lateral_meniscus")}
    surfs = lenhart2015_surfaces(root)
    if not patella:
        surfs = {k: v for k, v in surfs.items() if SURFACE_OWNER.get(k) != "patella"}
    lig = ligaments or LigamentsParams(source="table", table=root / "ligaments" / "ligaments_lenhart2015.csv")
    F = np.eye(4)
    F[:3, 3] = LENHART2015_PATELLA_OFFSET  # OpenSim patella_r frame (the patella was moved by it)
    frames = {"patella": F.tolist()} if patella else {}
    model, _ = build_model(surfs, name="lenhart2015", side="right", ligaments=lig, contact=contact,
                           materials=MaterialsParams(anatomical_frames="identity", frames=frames),
                           menisci=MenisciParams(enabled=menisci), hex_meshes=hex_meshes)
    model.meta["frames"] = ("model frame = OpenSim tibia_proximal_r at all-zero knee coordinates (mm); femur "
                            "anatomical frame = femur_distal_r, tibia = tibia_proximal_r, patella = patella_r")
    return model


# ---------------------------------------------------------------------------
def _write_kdeck(model: Model, path: Path, provenance: dict | None = None) -> None:
    try:
        from ..formats import native
    except ImportError as e:  # pragma: no cover - formats area not present
        raise KneeprepError(f"cannot write {path}: kneeprep.formats.native is not available ({e})") from None
    native.write_kdeck(model, path, provenance=provenance)


def _specimen_inputs(spec, layout):
    """Surfaces, landmarks and hex meshes of a Specimen build (paths from the Layout)."""
    from ..structures import MENISCI
    surfaces = {s: read_stl(layout.surface(s)) for s in spec.data.structures if s not in MENISCI}
    landmarks = None
    if spec.data.landmarks is not None:
        from .landmarks import read_landmarks
        lm = spec.data.landmarks
        T = np.asarray(lm.to_specimen, float) if lm.to_specimen is not None else None
        landmarks = read_landmarks(lm.path, frame=None if lm.frame == "auto" else lm.frame, transform=T)
    hex_meshes = {m: layout.hex_mesh(m) for m in spec.data.structures if m in MENISCI}
    return surfaces, landmarks, hex_meshes


def run_assemble(spec, layout, out_dir) -> dict:
    """Assemble stage: Specimen + Layout -> out_dir/model.kdeck + out_dir/assemble_report.json.

    Returns a summary dict (spring count, estimated springs, paths)."""
    from ..io_util import write_json_atomic
    from ..structures import MENISCI
    out_dir = Path(out_dir)
    d = spec.data
    surfaces, landmarks, hex_meshes = _specimen_inputs(spec, layout)
    men = MenisciParams.model_validate(d.menisci)
    if men.enabled and not any(m in d.structures for m in MENISCI):
        men = men.model_copy(update={"enabled": False})
    model, report = build_model(
        surfaces, name=spec.id, side=spec.side, ligaments=LigamentsParams.model_validate(d.ligaments),
        contact=ContactParams.model_validate(d.contact), materials=MaterialsParams.model_validate(d.materials),
        menisci=men, landmarks=landmarks, hex_meshes=hex_meshes)
    _write_kdeck(model, out_dir / "model.kdeck", provenance={"specimen": spec.id, "stage": "assemble"})
    write_json_atomic(out_dir / "assemble_report.json", report)
    return {"springs": len(model.springs), "estimated": sum(s.estimated for s in model.springs),
            "contacts": len(model.contacts), "hex_bodies": len(model.hex_bodies),
            "model": str(out_dir / "model.kdeck")}


def run_decks(spec_or_kdeck, layout_or_cases, conditions=None, out_root=None) -> dict:
    """Deck stage: for every condition x load case write <out_root>/<condition>/<case>/<case>.kdeck
    and .inp.

    Two call forms: ``run_decks(spec, layout)`` (the stage runner: model from layout.model,
    cases and conditions from the specimen) or ``run_decks(model_kdeck, cases, conditions,
    out_root)`` with lists of case / condition parameter objects or dicts.
    """
    from pydantic import TypeAdapter

    from .conditions import apply_condition, expand_conditions
    from .loads import make_case
    from .params import ConditionParams, LoadCaseParams
    if out_root is None:  # (spec, layout)
        spec, layout = spec_or_kdeck, layout_or_cases
        kdeck, cases, conds, out_root = layout.model, spec.data.cases, spec.data.conditions, layout.root
        side = spec.side
    else:
        kdeck, cases, conds, side = spec_or_kdeck, layout_or_cases, conditions or [{"name": "intact"}], None
    from ..formats import native
    base = native.read_kdeck(kdeck)
    ta = TypeAdapter(LoadCaseParams)
    cases = [c if not isinstance(c, dict) else ta.validate_python(c) for c in cases]
    conds = [c if not isinstance(c, dict) else ConditionParams.model_validate(c) for c in conds]
    try:
        from ..formats import abaqus
    except ImportError:
        abaqus = None
    done = {}
    for cond in expand_conditions(conds):
        for case in cases:
            m = make_case(base, case, side=side or base.meta.get("side", "right"))
            m = apply_condition(m, cond)  # after the case, so conditions may target case loads
            d = Path(out_root) / cond.name / case.name
            native.write_kdeck(m, d / f"{case.name}.kdeck",
                               provenance={"condition": cond.name, "case": case.name, "base": str(kdeck)})
            written = [str(d / f"{case.name}.kdeck")]
            if abaqus is not None:
                abaqus.write_inp(m, d / f"{case.name}.inp")
                written.append(str(d / f"{case.name}.inp"))
            done[f"{cond.name}/{case.name}"] = written
    return done

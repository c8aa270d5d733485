"""specimen.yaml: load, validate and resolve into a frozen Specimen.

A specimen file describes one knee: who it is (id, side), where it starts
(images, user label maps or ready surfaces), its digitized landmarks, and the
parameters of every later stage.  Relative paths resolve against the YAML
file's folder.  Invalid files raise :class:`kneeprep.errors.SpecimenError` with
one line per problem, each naming the key path (``images.mr.path: file not
found: /data/mr.nii.gz``).

The schema is documented field by field in docs/specimen.md and in the
commented template templates/specimen_template.yaml.
"""
from __future__ import annotations

from pathlib import Path
from typing import Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from .errors import SpecimenError
from .geometry.mesh_params import MeshParams
from .geometry.params import QualityThresholds, SurfaceParams
from .imaging.params import RegistrationParams, SegmentationParams
from .model.params import (ConditionParams, ContactParams, LigamentsParams, LoadCaseParams, MaterialsParams,
                           MenisciParams)
from .solver.params import SolverParams
from .structures import STRUCTURES

SCHEMA_VERSION = 1


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class ImageRef(_Strict):
    path: Path = Field(description="DICOM folder, NIfTI (.nii/.nii.gz), NRRD (.nrrd/.nhdr) or MHA/MHD file.")
    series_uid: str | None = Field(None, description="DICOM SeriesInstanceUID to pick when the folder holds several series.")


class Images(_Strict):
    ct: ImageRef | None = Field(None, description="CT volume (bone). Defines the specimen frame.")
    mr: ImageRef | None = Field(None, description="MR volume (cartilage, menisci); registered rigidly to the CT.")


class LabelMap(_Strict):
    path: Path = Field(description="Label map file (any image format above), e.g. exported from 3D Slicer or ITK-SNAP.")
    grid: Literal["ct", "mr"] = Field("ct", description="Image whose physical space the label map is in (mr maps are carried through the MR->CT registration).")
    mapping: dict[str, int] = Field(description="structure name -> label value in this file; the structures given here are used as they are instead of being segmented.")

    @field_validator("mapping")
    @classmethod
    def _known_structures(cls, v: dict[str, int]) -> dict[str, int]:
        bad = [k for k in v if k not in STRUCTURES]
        if bad:
            raise ValueError(f"unknown structure(s) {bad}; known: {', '.join(STRUCTURES)}")
        vals = list(v.values())
        if len(set(vals)) != len(vals):
            raise ValueError("two structures share one label value")
        return v


class Surfaces(_Strict):
    files: dict[str, Path] = Field(default_factory=dict, description="structure name -> ready surface file (.stl/.vtp/.ply/.obj, mm, specimen frame). A specimen given this way skips images, segment and surfaces.")
    scale: float = Field(1.0, gt=0, description="Factor applied to the coordinates of `files` to get mm (0.001 m files: 1000).")
    params: SurfaceParams = Field(default_factory=SurfaceParams, description="Surface extraction from labels (smoothing, decimation, repair).")

    @field_validator("files")
    @classmethod
    def _known(cls, v: dict[str, Path]) -> dict[str, Path]:
        bad = [k for k in v if k not in STRUCTURES]
        if bad:
            raise ValueError(f"unknown structure(s) {bad}; known: {', '.join(STRUCTURES)}")
        return v


class Landmarks(_Strict):
    path: Path = Field(description="3D Slicer markups (.mrk.json), legacy .fcsv or CSV (name,x,y,z) file.")
    frame: Literal["auto", "LPS", "RAS"] = Field("auto", description="Coordinate system of the file; auto = what the file says (Slicer markups and .fcsv say it; CSV defaults to LPS).")
    to_specimen: list[list[float]] | None = Field(None, description="Optional 4x4 transform from the landmark frame into the specimen frame.")


class SpecimenInfo(_Strict):
    id: str = Field(pattern=r"^[A-Za-z0-9_.-]+$", description="Specimen identifier (used in paths).")
    side: Literal["left", "right"] = Field(description="Which knee.")
    description: str = ""


class Measured(_Strict):
    path: Path = Field(description="Measured trial: kinematics CSV (results-contract columns) or OpenSim .sto body transforms.")
    case: str = Field(description="Load case the trial corresponds to.")
    condition: str = Field("intact", description="Condition the trial corresponds to.")
    role: Literal["fit", "holdout"] = Field("fit", description="Use the trial for fitting or only for judging.")
    align: Literal["time", "cycle"] = Field("time", description="time: the trial's time_s is the simulation's time; cycle: the trial's frames are one cycle of a periodic protocol (e.g. phase-binned dynamic MRI), matched to the simulated cycle by its phase.")
    cycle_start_s: float | None = Field(None, description="align=cycle: simulated time [s] at which the cycle to compare starts.")
    cycle_period_s: float | None = Field(None, gt=0, description="align=cycle: period of the protocol [s].")


class SpecimenFile(_Strict):
    """The whole specimen.yaml."""
    schema_version: int = Field(SCHEMA_VERSION, description="Schema version of this file.")
    specimen: SpecimenInfo
    images: Images | None = None
    registration: RegistrationParams = Field(default_factory=RegistrationParams, description="MR->CT rigid registration (Mattes mutual information, multi-resolution).")
    mr_interpolation: Literal["linear", "bspline"] = Field("linear", description="Interpolator used to resample the MR into the CT grid.")
    labels: list[LabelMap] = Field(default_factory=list, description="User label maps replacing segmentation for the structures they map.")
    segmentation: SegmentationParams = Field(default_factory=SegmentationParams, description="CT bone and MR cartilage/meniscus segmentation.")
    surfaces: Surfaces = Field(default_factory=Surfaces)
    landmarks: Landmarks | None = None
    structures: list[str] = Field(default_factory=lambda: list(STRUCTURES), description="Structures to build.")
    mesh: MeshParams = Field(default_factory=MeshParams, description="Hex template morphing onto cartilage and menisci (`side` is taken from `specimen.side`).")
    quality: QualityThresholds = Field(default_factory=QualityThresholds, description="Mesh-quality acceptance thresholds (min scaled Jacobian and max aspect ratio also steer the mesh stage unless `mesh` sets its own).")
    ligaments: LigamentsParams = Field(default_factory=LigamentsParams, description="Ligament bundles: attachments (landmarks, table or atlas), Blankevoort parameters, overrides.")
    menisci: MenisciParams = Field(default_factory=MenisciParams, description="Meniscus material, horn and periphery springs.")
    contact: ContactParams = Field(default_factory=ContactParams, description="Contact pairs and pressure-overclosure laws.")
    materials: MaterialsParams = Field(default_factory=MaterialsParams, description="Densities and the body held fixed.")
    cases: list[LoadCaseParams] = Field(default_factory=list, description="Load cases (laxity, passive_flexion, gait, dynamic_mri, anterior_laxity_peer), each selected by `kind`.")
    conditions: list[ConditionParams] = Field(default_factory=lambda: [ConditionParams(name="intact", preset="intact")], description="Conditions (intact, acl_deficient, pcl_residual, hamstrings, explicit changes, sweeps).")
    solver: SolverParams = Field(default_factory=SolverParams, description="Run controls of the bundled explicit solver.")
    measured: list[Measured] = Field(default_factory=list, description="Measured trials for `kneeprep loop`.")
    overlays: list[Path] = Field(default_factory=list, description="Effect overlays written by `kneeprep loop` (overlay.yaml), applied to the assembled model in order.")

    @field_validator("structures")
    @classmethod
    def _structures(cls, v: list[str]) -> list[str]:
        bad = [k for k in v if k not in STRUCTURES]
        if bad:
            raise ValueError(f"unknown structure(s) {bad}; known: {', '.join(STRUCTURES)}")
        if len(set(v)) != len(v):
            raise ValueError("duplicate structure names")
        return v


class Specimen(BaseModel):
    """A validated specimen with every path absolute."""
    model_config = ConfigDict(frozen=True, arbitrary_types_allowed=True)
    path: Path
    data: SpecimenFile

    @property
    def id(self) -> str:
        return self.data.specimen.id

    @property
    def side(self) -> str:
        return self.data.specimen.side

    @property
    def folder(self) -> Path:
        return self.path.parent

    @property
    def starts_from(self) -> Literal["images", "labels", "surfaces"]:
        d = self.data
        if d.surfaces.files:
            return "surfaces"
        if d.images is None or (d.images.ct is None and d.images.mr is None):
            return "labels"
        return "images"


# ---------------------------------------------------------------------------
def _fmt_loc(loc: tuple) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + str(part)
    return out or "(top level)"


def _resolve_paths(data: SpecimenFile, base: Path) -> tuple[SpecimenFile, list[str]]:
    """Make every path absolute against ``base`` and check that inputs exist."""
    problems: list[str] = []
    raw = data.model_dump()

    def fix(obj, loc: str, must_exist: bool = True):
        p = Path(obj)
        p = p if p.is_absolute() else (base / p)
        p = p.resolve()
        if must_exist and not p.exists():
            problems.append(f"{loc}: file not found: {p}")
        return p

    if raw.get("images"):
        for mod in ("ct", "mr"):
            ref = raw["images"].get(mod)
            if ref:
                ref["path"] = fix(ref["path"], f"images.{mod}.path")
    for i, lm in enumerate(raw.get("labels", [])):
        lm["path"] = fix(lm["path"], f"labels[{i}].path")
    for k, v in raw["surfaces"]["files"].items():
        raw["surfaces"]["files"][k] = fix(v, f"surfaces.files.{k}")
    if raw.get("landmarks"):
        raw["landmarks"]["path"] = fix(raw["landmarks"]["path"], "landmarks.path")
    for i, m in enumerate(raw.get("measured", [])):
        m["path"] = fix(m["path"], f"measured[{i}].path")
    raw["overlays"] = [fix(o, f"overlays[{i}]") for i, o in enumerate(raw.get("overlays", []))]
    # later-stage sections may carry file references under keys ending in "path"/"file"
    for sec in ("ligaments", "menisci", "contact", "materials"):
        _fix_nested(raw.get(sec), sec, fix)
    for sec in ("cases", "conditions"):
        for i, item in enumerate(raw.get(sec) or []):
            _fix_nested(item, f"{sec}[{i}]", fix)
    return SpecimenFile.model_validate(raw), problems


_PATH_KEYS = {"path", "file", "table", "profile", "protocol"}


def _fix_nested(obj, loc: str, fix) -> None:
    if isinstance(obj, dict):
        for k, v in list(obj.items()):
            if isinstance(v, (str, Path)) and (k in _PATH_KEYS or k.endswith("_path") or k.endswith("_file")):
                obj[k] = str(fix(v, f"{loc}.{k}"))
            else:
                _fix_nested(v, f"{loc}.{k}", fix)
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            _fix_nested(v, f"{loc}[{i}]", fix)


def _check_start(data: SpecimenFile) -> list[str]:
    """A specimen must say where it starts: images, label maps or surfaces."""
    problems = []
    has_images = data.images is not None and (data.images.ct is not None or data.images.mr is not None)
    if not (has_images or data.labels or data.surfaces.files):
        problems.append("images: none of images, labels or surfaces.files is given: the specimen has nothing to start from")
    if data.surfaces.files:
        missing = [s for s in data.structures if s not in data.surfaces.files]
        if missing:
            problems.append(f"surfaces.files: no surface given for structure(s) {missing} listed in `structures`")
    elif has_images:
        mapped = {s for lm in data.labels for s in lm.mapping}
        need_mr = [s for s in data.structures if s not in mapped and s not in ("femur", "tibia", "patella", "fibula")]
        need_ct = [s for s in data.structures if s not in mapped and s in ("femur", "tibia", "patella", "fibula")]
        if need_ct and data.images.ct is None:
            problems.append(f"images.ct: required to segment {need_ct} (or give them in `labels`)")
        if need_mr and data.images.mr is None:
            problems.append(f"images.mr: required to segment {need_mr} (or give them in `labels`)")
    return problems


def load_specimen(path: str | Path) -> Specimen:
    """Read, validate and resolve a specimen.yaml.

    Raises
    ------
    SpecimenError
        One line per problem, each naming the key path and what was expected.
    """
    path = Path(path).resolve()
    if not path.exists():
        raise SpecimenError(path, [f"(file): not found: {path}"])
    try:
        raw = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}" if mark else "?"
        raise SpecimenError(path, [f"(yaml): not valid YAML at {where}: {getattr(e, 'problem', e)}"]) from None
    if not isinstance(raw, dict):
        raise SpecimenError(path, ["(top level): expected a mapping of sections, got " + type(raw).__name__])
    try:
        data = SpecimenFile.model_validate(raw)
    except ValidationError as e:
        problems = []
        for err in e.errors():
            loc = _fmt_loc(err["loc"])
            msg = err["msg"]
            if err["type"] == "extra_forbidden":
                msg = "unknown key (check spelling; see templates/specimen_template.yaml)"
            elif err["type"] == "missing":
                msg = "required key missing"
            else:
                msg = f"{msg} (got {err.get('input')!r})" if "input" in err and not isinstance(err.get("input"), dict) else msg
            problems.append(f"{loc}: {msg}")
        raise SpecimenError(path, problems) from None
    if data.schema_version != SCHEMA_VERSION:
        raise SpecimenError(path, [f"schema_version: this kneeprep reads version {SCHEMA_VERSION}, got {data.schema_version}"])
    data, problems = _resolve_paths(data, path.parent)
    problems += _check_start(data)
    if problems:
        raise SpecimenError(path, problems)
    return Specimen(path=path, data=data)

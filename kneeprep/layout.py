"""The results layout: where every stage of a build puts its files.

This is the only module that knows the paths; the CLI, the stage runner and the
Snakemake pipeline (pipelines/) all ask it.  Layout of a build directory OUT::

    OUT/manifest.json                   stage records (hashes, params, timings, status)
    OUT/images/                         ct.nii.gz, mr.nii.gz, registration.json
    OUT/segment/                        labels.nii.gz, segment_report.json
    OUT/surfaces/                       <structure>.stl, surface_report.json
    OUT/mesh/                           <structure>.vtu, mesh_quality.json
    OUT/assemble/                       model.kdeck, assemble_report.json
    OUT/<condition>/<case>/             <case>.inp, <case>.kdeck, results.h5,
                                        kinematics.csv, forces.csv, post_summary.json
    OUT/report/                         index.html, *.png, *.csv
    OUT/loop/                           loop_report.json, report.html, overlays
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

#: The whole-specimen stages in build order. Per-case stages (decks, solve, post)
#: write below OUT/<condition>/<case>/.
STAGES = ("images", "segment", "surfaces", "mesh", "assemble", "decks", "solve", "post", "report")
PER_CASE_STAGES = ("decks", "solve", "post")


def build_dir(out: str | Path | None, specimen_id: str) -> Path:
    """The build directory: ``out`` if given, else ``results/<specimen id>``."""
    return Path(out) if out else Path("results") / specimen_id


@dataclass(frozen=True)
class Layout:
    """Paths of one build directory (one specimen)."""
    root: Path

    @classmethod
    def of(cls, root: str | Path) -> "Layout":
        return cls(Path(root).resolve())

    @property
    def manifest(self) -> Path:
        return self.root / "manifest.json"

    def stage_dir(self, stage: str) -> Path:
        if stage not in STAGES and stage != "loop":
            raise KeyError(f"unknown stage {stage!r}; stages are {', '.join(STAGES)}")
        if stage in PER_CASE_STAGES:
            raise KeyError(f"stage {stage!r} writes per condition and case: use case_dir()")
        return self.root / stage

    # whole-specimen outputs -------------------------------------------
    @property
    def images(self) -> Path:
        return self.root / "images"

    @property
    def ct(self) -> Path:
        return self.images / "ct.nii.gz"

    @property
    def mr(self) -> Path:
        return self.images / "mr.nii.gz"

    @property
    def registration(self) -> Path:
        return self.images / "registration.json"

    @property
    def segment(self) -> Path:
        return self.root / "segment"

    @property
    def labels(self) -> Path:
        return self.segment / "labels.nii.gz"

    @property
    def surfaces(self) -> Path:
        return self.root / "surfaces"

    def surface(self, structure: str) -> Path:
        return self.surfaces / f"{structure}.stl"

    @property
    def mesh(self) -> Path:
        return self.root / "mesh"

    def hex_mesh(self, structure: str) -> Path:
        return self.mesh / f"{structure}.vtu"

    @property
    def assemble(self) -> Path:
        return self.root / "assemble"

    @property
    def model(self) -> Path:
        return self.assemble / "model.kdeck"

    @property
    def report(self) -> Path:
        return self.root / "report"

    @property
    def loop(self) -> Path:
        return self.root / "loop"

    # per condition and load case --------------------------------------
    def case_dir(self, condition: str, case: str) -> Path:
        return self.root / condition / case

    def inp(self, condition: str, case: str) -> Path:
        return self.case_dir(condition, case) / f"{case}.inp"

    def kdeck(self, condition: str, case: str) -> Path:
        return self.case_dir(condition, case) / f"{case}.kdeck"

    def results(self, condition: str, case: str) -> Path:
        return self.case_dir(condition, case) / "results.h5"

    def kinematics(self, condition: str, case: str) -> Path:
        return self.case_dir(condition, case) / "kinematics.csv"

    def forces(self, condition: str, case: str) -> Path:
        return self.case_dir(condition, case) / "forces.csv"

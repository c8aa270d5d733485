"""specimen.yaml sections of the surfaces stage and of mesh-quality checks.

Light module: imports only pydantic (the integrator composes these models into
the Specimen schema).  Lengths in mm.
"""
from __future__ import annotations

from typing import Literal, Optional

from pydantic import BaseModel, ConfigDict, Field


class SurfaceParams(BaseModel):
    """How a label map becomes a triangulated surface (``surfaces`` section)."""

    model_config = ConfigDict(extra="forbid")

    presmooth_sigma_vox: float = Field(
        0.5, ge=0.0, le=3.0,
        description="Standard deviation (in voxels, per axis) of the Gaussian applied to the "
                    "binary mask before marching cubes; 0 = none. Light smoothing (<= 0.6) "
                    "removes voxel staircases without thinning 2-3-voxel cartilage.")
    volume_matched_level: bool = Field(
        True,
        description="Extract the presmoothed surface at the iso-level in [0.3, 0.7] at "
                    "which the Taubin-smoothed surface encloses the unsmoothed binary's volume "
                    "(within 0.2 %) instead of at 0.5: the blur takes volume from thin and "
                    "noisy parts (a noisy 1-2 voxel segmented patellar cartilage lost 4.7 % at "
                    "0.5). Thick structures stay at 0.5 at no extra cost.")
    max_grid_mm: Optional[float] = Field(
        0.4, gt=0.0,
        description="Axes whose voxel spacing is finer than this [mm] are meshed on every "
                    "s-th voxel (s = floor(max_grid_mm / spacing), blur widened to s * "
                    "presmooth_sigma_vox voxels as anti-alias filter), e.g. a 0.18 mm CT "
                    "is meshed at 0.36 mm; null = always the full voxel grid. Should stay "
                    "at or below half of target_edge_mm.")
    smoothing: Literal["taubin", "none"] = Field(
        "taubin", description="Mesh smoothing after marching cubes: 'taubin' (lambda/mu, "
                              "volume preserving low-pass) or 'none'.")
    smoothing_iterations: int = Field(
        20, ge=0, le=500, description="Number of Taubin lambda/mu iteration pairs.")
    taubin_lambda: float = Field(0.5, gt=0.0, lt=1.0, description="Taubin shrink step lambda.")
    taubin_mu: float = Field(-0.53, lt=0.0, gt=-1.0,
                             description="Taubin inflate step mu (|mu| slightly > lambda).")
    target_edge_mm: Optional[float] = Field(
        0.8, gt=0.0, description="Target mean edge length after decimation [mm]; null = keep "
                                 "the marching-cubes resolution. Never refines.")
    post_smoothing_iterations: int = Field(
        3, ge=0, le=100,
        description="Taubin iteration pairs after decimation; they relax the sliver "
                    "triangles quadric decimation leaves (triangles with a corner below 10 deg: "
                    "about 2 % -> 0.5 %) at a cost of < 0.01 mm in distance.")
    keep_largest_component: bool = Field(
        True, description="Keep only the largest connected component of the label "
                          "(drops stray voxels) before meshing.")
    fill_holes: bool = Field(
        True, description="Fill enclosed cavities of the label before meshing (a closed "
                          "structure gets one outer surface).")
    topology_repair: Literal["none", "fill_tunnels"] = Field(
        "none",
        description="Repair of a structure whose extracted surface has handles (genus > 0, e.g. "
                    "thin segmented cartilage with pinholes and diagonal gaps through a "
                    "one-voxel sheet): 'fill_tunnels' adds to the label mask the smallest "
                    "plugs (one-voxel membranes where each tunnel is narrowest, found by "
                    "topology-preserving thinning of the box around it, 6-connected "
                    "foreground) that make it genus 0, then extracts again; structures of "
                    "genus 0 are not touched. 'none' keeps the label's topology. The report's "
                    "`topology` entry gives genus before / after, voxels and volume added.")
    topology_max_added_fraction: float = Field(
        0.02, gt=0.0, lt=1.0,
        description="With topology_repair: plugs are added smallest first while their total "
                    "volume stays within this fraction of the label's voxel volume; tunnels "
                    "whose plugs would exceed it are left (and reported).")
    topology_plugs_avoid_labels: bool = Field(
        True,
        description="With topology_repair: plugs avoid voxels of other labels (thinned away "
                    "first), so a hole in a cartilage sheet that the bone label fills is capped "
                    "on the joint side instead of being filled with bone voxels.")
    max_volume_change: float = Field(
        0.02, gt=0.0, lt=1.0,
        description="Largest allowed relative change of enclosed volume caused by smoothing "
                    "and decimation (measured against the marching-cubes surface of the "
                    "unsmoothed binary, before the final volume restoration); exceeding it "
                    "raises MeshError.")


class QualityThresholds(BaseModel):
    """Acceptance limits for hexahedral mesh quality (``mesh.quality`` section).

    Defaults are the targets of the hex-meshing issue: every element has a
    positive Jacobian at every corner, minimum scaled Jacobian >= 0.3 and
    >= 0.5 for 99 % of elements, aspect ratio <= 10.
    """

    model_config = ConfigDict(extra="forbid")

    min_jacobian: float = Field(
        0.0, description="Every element's minimum corner Jacobian must be > this [mm^3].")
    min_scaled_jacobian: float = Field(
        0.3, ge=-1.0, le=1.0, description="Every element's scaled Jacobian must be >= this.")
    scaled_jacobian_bulk: float = Field(
        0.5, ge=-1.0, le=1.0,
        description="Scaled Jacobian that at least `scaled_jacobian_bulk_fraction` of the "
                    "elements must reach.")
    scaled_jacobian_bulk_fraction: float = Field(
        0.99, gt=0.0, le=1.0, description="Fraction of elements that must reach "
                                          "`scaled_jacobian_bulk`.")
    max_aspect_ratio: float = Field(
        10.0, ge=1.0, description="Every element's aspect ratio (longest / shortest edge) "
                                  "must be <= this.")
    max_skew: Optional[float] = Field(None, ge=0.0, le=1.0,
                                      description="Optional limit on skew (0 = none, 1 = flat).")
    max_taper: Optional[float] = Field(None, ge=0.0, description="Optional limit on taper.")
    max_warpage_deg: Optional[float] = Field(
        None, ge=0.0, le=180.0, description="Optional limit on face warp angle [deg].")

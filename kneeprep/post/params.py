"""specimen.yaml section of the post and report stages (light module: pydantic only)."""
from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class PostParams(BaseModel):
    """Post-processing of solver results into kinematics and force tables."""

    model_config = ConfigDict(extra="forbid")

    translation: Literal["floating", "projected", "tibial", "femoral"] = Field(
        "floating", description="Grood-Suntay translation convention: 'floating' = Grood & Suntay's "
        "decomposition of the femoral-origin -> tibial-origin vector on the (non-orthogonal) e1/e2/e3 "
        "axes; 'projected' = its orthogonal projections on those axes; 'tibial' / 'femoral' = its "
        "components in the tibial / femoral anatomical frame (clinical axes). See docs/kinematics.md.")
    femur_body: str = Field("femur", description="Name of the femur rigid body in the model.")
    tibia_body: str = Field("tibia", description="Name of the tibia rigid body in the model.")
    patella_body: str = Field("patella", description="Name of the patella rigid body (PF columns are "
                              "written only if it exists).")


class ReportParams(BaseModel):
    """The HTML/PNG report of a build."""

    model_config = ConfigDict(extra="forbid")

    dpi: int = Field(150, ge=50, le=600, description="Resolution of the PNG figures (dots per inch).")
    laxity_bin_deg: float = Field(5.0, gt=0, le=30, description="Flexion bin width (deg) when grouping "
                                  "laxity-test frames into an envelope.")
    title: str | None = Field(None, description="Report title; default 'kneeprep report: <specimen id>'.")

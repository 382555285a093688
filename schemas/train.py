"""Artifacts of stage `train`: the encoder, the instance neural meshes, the training log."""

from __future__ import annotations

from typing import ClassVar

from pydantic import BaseModel, Field

from schemas.common import ObjectId
from schemas.npz import ArraySpec, NpzSpec


class InstanceMeshRow(BaseModel):
    """artifacts/train/instances.parquet: which mesh of meshes.npz belongs to which object."""

    SCHEMA_VERSION: ClassVar[int] = 1
    object_id: ObjectId
    mesh_index: int = Field(ge=0, description="row of `features` in meshes.npz")
    num_views: int = Field(ge=1)


class EpochRow(BaseModel):
    """artifacts/train/history.parquet: one row per epoch (timing goes to run_info.json: it is not reproducible)."""

    SCHEMA_VERSION: ClassVar[int] = 2
    epoch: int
    loss: float = Field(description="mean training loss of the epoch")
    fg_loss: float = Field(description="contrastive (foreground) part")
    bg_loss: float = Field(description="background part")


MESHES_NPZ = NpzSpec("instance neural meshes", {
    "vertices": ArraySpec("float32", ("K", 3), "icosphere vertices, instance frame"),
    "faces": ArraySpec("int64", ("F", 3), ""),
    "features": ArraySpec("float32", ("Y", "K", "D"), "unit-norm vertex features per instance"),
    "clutter": ArraySpec("float32", (None, "D"), "background (clutter) features seen in training"),
})


class CalibrationRow(BaseModel):
    """artifacts/train/calibration.parquet: the input camera of each view set as estimated from its silhouettes
    (meshpose.model.orbit_calibration); empty when train.orbit_calibration is off (the paper's P_y = I)."""

    SCHEMA_VERSION: ClassVar[int] = 1
    object_id: ObjectId
    elevation_deg: float = Field(description="input camera elevation in the upright instance frame")
    theta_deg: float = Field(description="input camera roll")
    scale: float = Field(gt=0, description="apparent size relative to the virtual camera; views are zoomed by 1/scale")
    score: float = Field(description="mean silhouette IoU at the estimate")
    nominal_score: float = Field(description="the same at P_y = I (elevation 0, roll 0, scale 1)")


class ViewCheckRow(BaseModel):
    """artifacts/train/view_checks.parquet: train's front/back self-check of each view (meshpose.model.view_check);
    empty when train.view_check is none. Merge's fine-tune applies the same verdicts."""

    SCHEMA_VERSION: ClassVar[int] = 1
    object_id: ObjectId
    view_index: int = Field(ge=0)
    own_score: float = Field(description="render-and-compare score at the pose the view was generated at")
    twin_score: float = Field(description="the same at its front/back twin (180° about the instance's up axis)")
    flagged: bool = Field(description="the twin won: the view was left out ('drop') or trained at the twin ('twin')")

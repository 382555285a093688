"""Tables of stage `prepare`: the unannotated images and, apart, their hidden ground truth."""

from __future__ import annotations

from typing import ClassVar, Literal

from pydantic import BaseModel, Field

from schemas.common import ObjectId, RelPath, Rotation9
from schemas.npz import ArraySpec, NpzSpec


class ImageRow(BaseModel):
    """One input image (artifacts/prepare/images.parquet). Carries no pose."""

    SCHEMA_VERSION: ClassVar[int] = 1
    image_id: ObjectId
    split: Literal["train", "test"] = Field(description="train images feed the pipeline; test images only evaluate")
    path: RelPath = Field(description="image file (PNG), relative to the workspace")
    width: int = Field(gt=0, description="pixels")
    height: int = Field(gt=0, description="pixels")
    category: str = Field(description="object category, e.g. 'car'")
    source: str = Field(description="where it came from: 'synthetic', 'pascal3d', 'kitti', 'folder'")
    box: list[float] | None = Field(default=None, description="optional object box (x0, y0, x1, y1) in pixels")
    downscale: float = Field(default=1.0, gt=0, description="factor applied on reading (huge images shrink)")


class GtPoseRow(BaseModel):
    """Ground-truth pose of an image (artifacts/prepare/hidden/gt_poses.parquet). Read only by evaluate and
    the few-shot anchor: train and merge never open it."""

    SCHEMA_VERSION: ClassVar[int] = 1
    image_id: ObjectId
    azimuth_deg: float
    elevation_deg: float
    theta_deg: float
    distance: float = Field(description="camera distance in object units")
    rotation: Rotation9
    coarse: bool = Field(default=False, description="only coarse angles known (PASCAL3D+ distance 0)")


class HiddenInstanceRow(BaseModel):
    """Synthetic world only: which hidden 3-D shape an image shows, and the camera that rendered it
    (artifacts/prepare/hidden/instances.parquet). Read only by the generate emulator, upper_bound and evaluate."""

    SCHEMA_VERSION: ClassVar[int] = 2
    image_id: ObjectId
    shape_id: ObjectId
    focal_px: float = Field(gt=0, description="focal length of the rendering camera, pixels")
    principal_u: float = Field(description="principal point column, pixels")
    principal_v: float = Field(description="principal point row, pixels")
    occluded: float = Field(default=0.0, ge=0, le=1, description="share of the object's pixels under occluders")


SHAPE_NPZ = NpzSpec("hidden shape", {
    "vertices": ArraySpec("float32", ("V", 3), "object frame, unit scale"),
    "faces": ArraySpec("int64", ("F", 3), "vertex indices"),
    "face_colors": ArraySpec("float32", ("F", 3), "RGB in [0, 1]"),
})

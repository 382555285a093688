"""Tables of stages `generate` and `superres`: the novel-view sets."""

from __future__ import annotations

from typing import ClassVar

from pydantic import BaseModel, Field

from schemas.common import ObjectId, RelPath, Rotation9
from schemas.npz import ArraySpec, NpzSpec


class ViewRow(BaseModel):
    """artifacts/generate/views.parquet (and superres/views.parquet): one row per generated view.

    The nominal pose is the paper's P_m = P_y·ΔP_m with P_y = I: the only pose training may use."""

    SCHEMA_VERSION: ClassVar[int] = 1
    object_id: ObjectId = Field(description="the input image this view set was generated from")
    view_index: int = Field(ge=0, description="row in the object's NPZ `images` array")
    delta_azimuth_deg: float
    delta_elevation_deg: float
    nominal_azimuth_deg: float = Field(description="instance frame")
    nominal_elevation_deg: float = Field(description="instance frame")
    nominal_theta_deg: float = Field(description="instance frame")
    nominal_rotation: Rotation9
    path: RelPath = Field(description="the object's NPZ, relative to the workspace")


class TrueViewPoseRow(BaseModel):
    """artifacts/generate/hidden/true_view_poses.parquet (emulator only): the pose a view really shows, in the
    object frame. For measuring the generator's noise; training never reads it."""

    SCHEMA_VERSION: ClassVar[int] = 2
    object_id: ObjectId
    view_index: int
    azimuth_deg: float
    elevation_deg: float
    theta_deg: float
    rotation: Rotation9
    janus: bool = Field(description="the view shows the object from the opposite side (front/back confusion)")
    hallucinated: bool = Field(default=False, description="the unseen side was drawn from the prior (another "
                                                          "instance or the mirrored front)")
    orbit_tilt_deg: float = Field(default=0.0, description="the view set's orbit tilt: the error of the input "
                                                           "elevation the generator assumed (degrees)")


VIEWS_NPZ = NpzSpec("view set", {
    "images": ArraySpec("uint8", ("M", "S", "S", 3), "views in table order, RGB, white background"),
})

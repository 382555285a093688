"""An exported estimator's folder (``pipeline export estimator``): what runs a trained model with onnxruntime and
numpy alone, torch not installed.

Files: ``encoder.onnx`` (input ``images`` (N, 3, S, S) float32 RGB in [0, 1], N dynamic; output ``features``
(N, d, h, w) float32, unit norm over d; the ImageNet normalisation is inside the graph), ``category_mesh.npz``
(:data:`schemas.merge.CATEGORY_MESH_NPZ`), ``pose_grid.npz`` (:data:`POSE_GRID_NPZ`: the fast search's grid and
its image-independent tables for the encoder's (h, w)) and ``estimator.json`` (:class:`EstimatorManifest`).
"""

from __future__ import annotations

from typing import ClassVar, Literal

from pydantic import BaseModel, ConfigDict, Field

from schemas.model import ModelSettings
from schemas.npz import ArraySpec, NpzSpec

ESTIMATOR_MANIFEST = "estimator.json"
ENCODER_ONNX = "encoder.onnx"
POSE_GRID_FILE = "pose_grid.npz"
ESTIMATOR_FORMAT = "meshpose-estimator"

POSE_GRID_NPZ = NpzSpec("pose grid and search tables", {
    "angles": ArraySpec("float64", ("P", 3), "grid poses (azimuth, elevation, theta), radians"),
    "rotations": ArraySpec("float64", ("P", 3, 3), "grid poses as rotations, mesh frame → camera"),
    "azimuth_deg": ArraySpec("float64", (None,), "the grid's azimuth axis, degrees"),
    "elevation_deg": ArraySpec("float64", (None,), "the grid's elevation axis, degrees"),
    "theta_deg": ArraySpec("float64", (None,), "the grid's in-plane axis, degrees"),
    "coarse_index": ArraySpec("int64", ("Pc",), "grid indices of the coarse sub-grid"),
    "coarse_cells": ArraySpec("int64", ("Pc", None), "flat similarity index of each visible coarse vertex's "
                                                     "nearest feature cell, padded with 0"),
    "coarse_count": ArraySpec("float32", ("Pc",), "visible coarse vertices per coarse pose (≥ 1)"),
    "coarse_vertex_index": ArraySpec("int64", (None,), "the coarse vertices (farthest-point subset)"),
    "stride": ArraySpec("int64", (3,), "sub-grid stride per axis"),
    "neighbour_offsets": ArraySpec("int64", (None, 3), "full-grid offsets around a coarse pose"),
    "vertices": ArraySpec("float32", ("K", 3), "the mesh's vertices the tables were built for"),
    "normals": ArraySpec("float32", ("K", 3), "their unit outward normals"),
})


class SearchTablesInfo(BaseModel):
    """The scalar fields of the stored search tables (``meshpose.inference.search.SearchTables``)."""

    model_config = ConfigDict(extra="forbid")
    h: int = Field(ge=1, description="feature-map rows the tables were built for")
    w: int = Field(ge=1, description="feature-map columns")
    coarse_shape: tuple[int, int, int] | None = Field(description="sizes of the coarse sub-grid's axes")
    azimuth_wraps: bool = Field(description="whether the azimuth axis is a full circle")
    coarse_step_rad: float = Field(gt=0, description="the coarse sub-grid's spacing, radians")
    coarse_step_deg: float = Field(gt=0, description="the coarse spacing asked for, degrees")
    coarse_vertices: int = Field(ge=1, description="the coarse vertex count asked for")


class EstimatorManifest(BaseModel):
    """estimator.json: what the folder holds, how it was made and how its encoder's input is laid out."""

    model_config = ConfigDict(extra="forbid")
    SCHEMA_VERSION: ClassVar[int] = 1
    format: Literal["meshpose-estimator"] = ESTIMATOR_FORMAT
    schema_version: int = Field(1, description="this manifest's layout version")
    versions: dict[str, str] = Field(description="meshpose, torch and onnx (opset) versions at export")
    exporter: str = Field(description="the torch ONNX exporter that wrote encoder.onnx")
    category: str | None = Field(description="the category the model was trained on")
    frame: Literal["instance", "learned", "object"] = Field(description="the frame of the mesh and the poses "
                                                                        "(ModelSettings.frame)")
    settings: ModelSettings = Field(description="the encoder and virtual camera the model was trained with")
    input: str = Field(description="the encoder's input layout and range")
    normalisation: str = Field(description="what the graph does to its input before the backbone")
    search: dict = Field(description="the search settings the pose grid was built from (SearchSettings)")
    tables: SearchTablesInfo
    source: str = Field(description="the model folder it was exported from")

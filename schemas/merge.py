"""Artifacts of stage `merge`: per-instance alignments and the category mesh."""

from __future__ import annotations

from pathlib import Path
from typing import ClassVar

import numpy as np
from pydantic import BaseModel, Field

from schemas.common import ObjectId, Rotation9
from schemas.io import ArtifactError
from schemas.npz import ArraySpec, NpzSpec, read_npz, write_npz


class AlignmentRow(BaseModel):
    """artifacts/merge/alignments.parquet: R* of each instance mesh into the category frame."""

    SCHEMA_VERSION: ClassVar[int] = 3
    object_id: ObjectId
    mesh_index: int
    rotation: Rotation9 = Field(description="R_category_from_instance: X_category = R·X_instance")
    score: float = Field(description="mean cosine agreement of aligned vertex features")
    feature_distance: float = Field(description="mean L2 distance of aligned unit features, in [0, 2]")
    merged: bool = Field(description="feature_distance < tau_merge: the mesh joined the category mesh")
    hypothesis: int = Field(default=0, description="which of the mesh's hypotheses won (0 = best search score)")
    hull_flipped: bool = Field(default=False, description="merge.hull_alignment turned the feature alignment 180° "
                                                           "about up (rotation is the turned one)")
    hull_registration_deg: float = Field(default=0.0, description="degrees of rotation merge.hull_alignment="
                                                                  "'register' added to the alignment")
    hull_asymmetry: float | None = Field(default=None, description="how far the instance's carved hull tells "
                                         "front from back (meshpose.model.hull_alignment.front_back_asymmetry); "
                                         "None where not measured (hull_alignment 'none', or not merged)")


CATEGORY_MESH_NPZ = NpzSpec("category neural mesh", {
    "vertices": ArraySpec("float32", ("K", 3), "icosphere vertices, category frame"),
    "faces": ArraySpec("int64", ("F", 3), ""),
    "features": ArraySpec("float32", ("K", "D"), "unit-norm merged vertex features"),
    "clutter": ArraySpec("float32", (None, "D"), "background (clutter) features seen in training"),
})


def write_category_mesh(path: str | Path, vertices, faces, features, clutter=None) -> None:
    """Write a category mesh (``CATEGORY_MESH_NPZ``) atomically: vertices (K, 3), faces (F, 3), unit features
    (K, d), clutter (C, d) (None → none), cast to the spec's dtypes."""
    d = int(np.asarray(features).shape[-1])
    clutter = np.zeros((0, d), np.float32) if clutter is None else np.asarray(clutter, np.float32)
    write_npz(path, {"vertices": np.asarray(vertices, np.float32), "faces": np.asarray(faces, np.int64),
                     "features": np.asarray(features, np.float32), "clutter": clutter}, CATEGORY_MESH_NPZ)


def read_category_mesh(path: str | Path, d: int) -> dict[str, np.ndarray]:
    """Read a category mesh whose features must have dimension ``d`` (its encoder's); ArtifactError naming the
    file otherwise."""
    mesh = read_npz(path, CATEGORY_MESH_NPZ)
    if mesh["features"].shape[-1] != d:
        raise ArtifactError(f"{path}: features have d = {mesh['features'].shape[-1]}, the encoder outputs d = {d}")
    return mesh

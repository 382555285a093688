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
    "vertices": ArraySpec("float32", ("K", 3), "icosphere (or proxy) vertices in the category frame "
                                               "(merge.level_frame: turned by the levelling)"),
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


CATEGORY_HULL_NPZ = NpzSpec("category hull", {
    "points": ArraySpec("float32", ("P", 3), "visual-hull voxel centres of the category's instances, category "
                                             "frame, object units"),
    "instance": ArraySpec("int32", ("P",), "which instance's hull each point belongs to, 0 … H−1"),
})


def write_category_hull(path: str | Path, hulls: list[np.ndarray]) -> None:
    """Write the instances' hulls (H arrays (P_i, 3), category frame; empty ones dropped) as one
    ``CATEGORY_HULL_NPZ`` atomically."""
    kept = [np.asarray(h, np.float32).reshape(-1, 3) for h in hulls if len(h)]
    points = np.concatenate(kept) if kept else np.zeros((0, 3), np.float32)
    instance = np.concatenate([np.full(len(h), i, np.int32) for i, h in enumerate(kept)]) if kept \
        else np.zeros(0, np.int32)
    write_npz(path, {"points": points, "instance": instance}, CATEGORY_HULL_NPZ)


def read_category_hull(path: str | Path, missing_ok: bool = False) -> list[np.ndarray] | None:
    """The H hulls (P_i, 3) float32 of a ``CATEGORY_HULL_NPZ`` file, in instance order (None when the file does
    not exist and ``missing_ok``: a model folder without hulls)."""
    if missing_ok and not Path(path).is_file():
        return None
    hull = read_npz(path, CATEGORY_HULL_NPZ)
    points, instance = hull["points"], hull["instance"]
    if len(instance) and (instance.min() < 0 or np.any(np.diff(instance) < 0)):
        raise ArtifactError(f"{path}: 'instance' must be non-negative and sorted")
    return [points[instance == i] for i in np.unique(instance)]


PHOTO_POSES_NPZ = NpzSpec("training photos' poses", {
    "rotations": ArraySpec("float64", ("M", 3, 3), "the training photos' cameras, model frame → camera (x_cam = "
                                                   "R·X + (0, 0, −distance)): merge's found without annotation "
                                                   "(each merged instance's view-set input camera turned by its "
                                                   "alignment), upper_bound's the true poses"),
})


FOREGROUND_HEAD_NPZ = NpzSpec("foreground head", {
    "weight": ArraySpec("float32", ("d",), "p(object | cell) = σ(weight·f + bias) for the encoder's unit feature f "
                                           "(meshpose.model.foreground_head: fitted on the training views over "
                                           "textures, the encoder frozen)"),
    "bias": ArraySpec("float32", (1,), "the logistic regression's bias"),
})


def write_foreground_head(path: str | Path, weight, bias: float) -> None:
    """Write a foreground head ((d,) weight, scalar bias) as ``FOREGROUND_HEAD_NPZ`` atomically."""
    write_npz(path, {"weight": np.asarray(weight, np.float32).reshape(-1),
                     "bias": np.asarray([bias], np.float32)}, FOREGROUND_HEAD_NPZ)


def read_foreground_head(path: str | Path, d: int, missing_ok: bool = False) -> tuple[np.ndarray, float] | None:
    """(weight (d,) float32, bias) of a ``FOREGROUND_HEAD_NPZ`` file whose weight must have the encoder's ``d``
    (None when it does not exist and ``missing_ok``: a model folder written without a head)."""
    if missing_ok and not Path(path).is_file():
        return None
    head = read_npz(path, FOREGROUND_HEAD_NPZ)
    if len(head["weight"]) != d:
        raise ArtifactError(f"{path}: the foreground head has d = {len(head['weight'])}, the encoder outputs d = {d}")
    return head["weight"], float(head["bias"][0])


def write_photo_poses(path: str | Path, rotations) -> None:
    """Write the training photos' rotations (M, 3, 3) as ``PHOTO_POSES_NPZ`` atomically."""
    write_npz(path, {"rotations": np.asarray(rotations, np.float64).reshape(-1, 3, 3)}, PHOTO_POSES_NPZ)


def read_photo_poses(path: str | Path, missing_ok: bool = False) -> np.ndarray | None:
    """The (M, 3, 3) float64 rotations of a ``PHOTO_POSES_NPZ`` file (None when it does not exist and
    ``missing_ok``: a model folder written without them)."""
    if missing_ok and not Path(path).is_file():
        return None
    return read_npz(path, PHOTO_POSES_NPZ)["rotations"]


def read_category_mesh(path: str | Path, d: int) -> dict[str, np.ndarray]:
    """Read a category mesh whose features must have dimension ``d`` (its encoder's); ArtifactError naming the
    file otherwise."""
    mesh = read_npz(path, CATEGORY_MESH_NPZ)
    if mesh["features"].shape[-1] != d:
        raise ArtifactError(f"{path}: features have d = {mesh['features'].shape[-1]}, the encoder outputs d = {d}")
    return mesh

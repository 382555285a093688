"""Trained models: train's instance meshes and the category-model folders (merge, upper_bound, few_shot)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from schemas.npz import read_npz
from schemas.parquet import read_rows
from schemas.train import MESHES_NPZ, InstanceMeshRow
from stages.base import Workspace

__all__ = ['InstanceMeshes', 'instance_meshes', 'model_folder']


@dataclass(frozen=True)
class InstanceMeshes:
    """train's output: one neural mesh per instance (shared icosphere) and the table of which is which.

    vertices (K, 3) float32, faces (F, 3) int64, features (Y, K, d) float32, clutter (C, d) float32; instances
    sorted by mesh index."""

    vertices: np.ndarray
    faces: np.ndarray
    features: np.ndarray
    clutter: np.ndarray
    instances: tuple[InstanceMeshRow, ...]
    encoder_path: Path


def instance_meshes(ws: Workspace) -> InstanceMeshes:
    train = ws.stage_dir("train")
    meshes = read_npz(train / "meshes.npz", MESHES_NPZ)
    rows = sorted(read_rows(train / "instances.parquet", InstanceMeshRow), key=lambda r: r.mesh_index)
    return InstanceMeshes(meshes["vertices"], meshes["faces"], meshes["features"], meshes["clutter"], tuple(rows),
                          train / "encoder.pt")


def model_folder(ws: Workspace, stage: str) -> Path:
    """A stage's category-model folder (merge, upper_bound, few_shot: ``schemas.model``'s layout)."""
    return ws.stage_dir(stage)

"""A trained category model on disk: its encoder checkpoint and its category neural mesh, typed.

Folder layout (``schemas.model``): ``encoder.pt`` — ``{"state_dict", "settings_json"}`` written atomically and
loaded with ``torch.load(weights_only=True)`` (no pickled code runs), the settings validated as
:class:`~schemas.model.ModelSettings`; ``category_mesh.npz`` — vertices (K, 3), faces (F, 3), features (K, d)
unit rows, clutter (C, d), checked against ``schemas.merge.CATEGORY_MESH_NPZ``; optionally ``category_hull.npz``
(the instances' carved hulls), ``photo_poses.npz`` (the training photos' cameras, model frame → camera) and
``foreground_head.npz`` (:class:`~meshpose.inference.feature_mask.ForegroundHead`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from meshpose.checkpoints import read_checkpoint, write_checkpoint
from meshpose.inference.feature_mask import ForegroundHead, foreground_head_of
from meshpose.model.camera import VirtualCamera
from schemas.merge import read_category_hull, read_category_mesh, read_photo_poses, write_category_mesh
from schemas.model import (
    ENCODER_FILE,
    HULL_FILE,
    MESH_FILE,
    PHOTO_POSES_FILE,
    ModelSettings,
    is_model_folder,
    write_optional_files,
)
from schemas.parquet import ArtifactError

__all__ = ["CategoryModel", "save_encoder", "load_encoder", "save_category_model", "load_category_model",
           "camera_of", "is_model_folder"]


def camera_of(settings: ModelSettings) -> VirtualCamera:
    """The virtual camera a model was trained with."""
    return VirtualCamera(image_size=settings.image_size, focal_px=settings.focal_px, distance=settings.distance,
                         feature_stride=settings.stride)


@dataclass
class CategoryModel:
    """A loaded category model.

    Attributes:
        encoder: the encoder Φ in eval mode (on the device it was loaded to).
        settings: how it was trained (camera, mesh, category, frame).
        vertices: (K, 3) float32 icosphere, the model's frame; faces: (F, 3) int64.
        features: (K, d) float32 unit vertex features; clutter: (C, d) float32 background features (C may be 0).
        folder: where it was read from (None when built in memory).
        hulls: the instances' carved hulls, H arrays (P_i, 3) float32 in the model's frame (object units), which
            the search's silhouette term projects; None when the folder has no ``category_hull.npz``.
        photo_rotations: (M, 3, 3) float64 the training photos' cameras (model frame → camera), whose
            elevations the search's elevation prior keeps to; None when the folder has no ``photo_poses.npz``.
        foreground_head: which feature cells show the object (masks for crops segment gave none, the search's
            ``feature_masks``); None when the folder has no ``foreground_head.npz``.
    """

    encoder: torch.nn.Module
    settings: ModelSettings
    vertices: np.ndarray
    faces: np.ndarray
    features: np.ndarray
    clutter: np.ndarray
    folder: Path | None = None
    hulls: list[np.ndarray] | None = None
    photo_rotations: np.ndarray | None = None
    foreground_head: ForegroundHead | None = None

    @property
    def camera(self) -> VirtualCamera:
        return camera_of(self.settings)

    @property
    def device(self) -> torch.device:
        return next(self.encoder.parameters()).device

    def feature_maps(self, crops: np.ndarray) -> torch.Tensor:
        """(N, S, S, 3) uint8 crops → (N, d, h, w) float32 unit feature maps on the encoder's device."""
        from meshpose.model.trainer import extract_features

        return extract_features(self.encoder, crops, batch_size=16)

    def pose_grid(self, azimuth_deg, elevation_deg, theta_deg):
        """The fast search's :class:`~meshpose.inference.grid.PoseGrid` for these degree axes, on the encoder's
        device."""
        from meshpose.inference.grid import PoseGrid

        return PoseGrid.build(self.vertices, self.camera, azimuth_deg, elevation_deg, theta_deg, device=self.device)


def save_encoder(path: Path, encoder: torch.nn.Module, settings: ModelSettings) -> None:
    """Write ``encoder``'s state dict and ``settings`` to ``path`` atomically (byte-identical for equal inputs)."""
    write_checkpoint(path, encoder, settings.model_dump_json())


def load_encoder(path: Path, device: str | torch.device = "cpu") -> tuple[torch.nn.Module, ModelSettings]:
    """→ (encoder in eval mode on ``device``, its settings). Raises ArtifactError naming the file."""
    from meshpose.model.encoder import build_encoder

    state, settings_json = read_checkpoint(path, "encoder")
    try:
        settings = ModelSettings.model_validate_json(settings_json)
        encoder = build_encoder(settings.encoder, d=settings.d, stride=settings.stride, tone=settings.input_tone)
        encoder.load_state_dict(state, strict=True)
    except Exception as exc:
        raise ArtifactError(f"{path}: not a valid encoder checkpoint ({exc})") from exc
    return encoder.to(device).eval(), settings


def save_category_model(folder: Path, encoder: torch.nn.Module, settings: ModelSettings, vertices, faces, features,
                        clutter, hulls: list[np.ndarray] | None = None,
                        photo_rotations: np.ndarray | None = None,
                        foreground_head: ForegroundHead | None = None) -> list[Path]:
    """Write a model folder (``encoder.pt``, ``category_mesh.npz``; ``category_hull.npz`` when ``hulls``, H
    arrays (P_i, 3) in the model's frame, are given, ``photo_poses.npz`` when ``photo_rotations``, (M, 3, 3)
    model frame → camera, are, and ``foreground_head.npz`` when ``foreground_head`` is; an old optional file is
    removed otherwise); returns the paths written."""
    folder = Path(folder)
    save_encoder(folder / ENCODER_FILE, encoder, settings)
    write_category_mesh(folder / MESH_FILE, vertices, faces, features, clutter)
    head = None if foreground_head is None else (foreground_head.weight, foreground_head.bias)
    return [folder / ENCODER_FILE, folder / MESH_FILE, *write_optional_files(folder, hulls, photo_rotations, head)]


def load_category_model(folder: Path, device: str | torch.device = "cpu") -> CategoryModel:
    """Read a model folder; raises ArtifactError naming the file that is missing or wrong."""
    folder = Path(folder)
    encoder, settings = load_encoder(folder / ENCODER_FILE, device)
    mesh = read_category_mesh(folder / MESH_FILE, settings.d)
    return CategoryModel(encoder, settings, mesh["vertices"], mesh["faces"], mesh["features"], mesh["clutter"],
                         folder, read_category_hull(folder / HULL_FILE, missing_ok=True),
                         read_photo_poses(folder / PHOTO_POSES_FILE, missing_ok=True),
                         foreground_head_of(folder, settings.d))

"""A trained category model's folder: ``encoder.pt`` (weights + :class:`ModelSettings`) and
``category_mesh.npz`` (schemas.merge.CATEGORY_MESH_NPZ), and optionally ``category_hull.npz``
(schemas.merge.CATEGORY_HULL_NPZ: the instances' carved hulls in the model's frame, which the search's silhouette
term compares with the test image's mask), and ``photo_poses.npz`` (schemas.merge.PHOTO_POSES_NPZ: the
training photos' cameras in the model's frame, whose elevations the search's elevation prior keeps to), and
``foreground_head.npz`` (schemas.merge.FOREGROUND_HEAD_NPZ: which feature cells show the object, for masks of
photos segment rejected). merge,
upper_bound and few_shot write this layout; evaluate, ``pipeline predict`` and the benchmarks read it through
``meshpose.inference.model``."""

from __future__ import annotations

from pathlib import Path
from typing import ClassVar, Literal

from pydantic import BaseModel, ConfigDict, Field

ENCODER_FILE = "encoder.pt"
MESH_FILE = "category_mesh.npz"
HULL_FILE = "category_hull.npz"  # optional: the instances' carved hulls, for the search's silhouette term
PHOTO_POSES_FILE = "photo_poses.npz"  # optional: the training photos' cameras, for the search's elevation prior
FOREGROUND_HEAD_FILE = "foreground_head.npz"  # optional: which feature cells show the object, for masks on clutter
InputTone = Literal["linear", "log"]  # the encoder's input tone (meshpose.model.encoder.tone_mapped)


def write_optional_files(folder: str | Path, hulls: list | None, photo_rotations,
                         foreground_head: tuple | None = None) -> list[Path]:
    """Write a model folder's optional files for what is given — ``HULL_FILE`` from ``hulls`` (H arrays (P_i, 3),
    the model's frame), ``PHOTO_POSES_FILE`` from ``photo_rotations`` ((M, 3, 3) model frame → camera),
    ``FOREGROUND_HEAD_FILE`` from ``foreground_head`` ((weight (d,), bias)) — and remove an old one for what is not
    (None or empty); returns the paths written."""
    from schemas.merge import write_category_hull, write_foreground_head, write_photo_poses

    folder = Path(folder)
    has_hulls = bool(hulls) and any(len(h) for h in hulls)
    has_photos = photo_rotations is not None and len(photo_rotations) > 0
    written = []
    for path, given, write, part in ((folder / HULL_FILE, has_hulls, write_category_hull, (hulls,)),
                                     (folder / PHOTO_POSES_FILE, has_photos, write_photo_poses, (photo_rotations,)),
                                     (folder / FOREGROUND_HEAD_FILE, foreground_head is not None,
                                      write_foreground_head, foreground_head)):
        if given:
            write(path, *part)
            written.append(path)
        else:
            path.unlink(missing_ok=True)
    return written


def is_model_folder(folder: str | Path) -> bool:
    """Whether ``folder`` holds a torch model (encoder.pt and category_mesh.npz)."""
    return (Path(folder) / ENCODER_FILE).is_file() and (Path(folder) / MESH_FILE).is_file()


class ModelSettings(BaseModel):
    """What rebuilds the encoder and the virtual camera it was trained with (stored inside encoder.pt as JSON)."""

    model_config = ConfigDict(extra="forbid")
    SCHEMA_VERSION: ClassVar[int] = 1
    encoder: Literal["resnet18", "resnet50", "resnet_tiny"] = Field(description="backbone name")
    d: int = Field(ge=1, description="feature dimension")
    stride: int = Field(ge=1, description="pixels per feature-map cell")
    image_size: int = Field(ge=8, description="virtual camera image side S, pixels")
    focal_px: float = Field(gt=0, description="virtual camera focal length, pixels")
    distance: float = Field(gt=0, description="virtual camera distance, object units")
    icosphere_radius: float = Field(gt=0, description="neural mesh sphere radius, object units")
    icosphere_subdivisions: int = Field(ge=0, description="icosphere subdivisions of the mesh")
    proxy_height: float = Field(default=1.0, gt=0, le=1, description="z semi-axis of the mesh over its radius "
                                                                     "(1 = the sphere)")
    category: str | None = Field(default=None, description="object category the model was trained on")
    input_tone: InputTone = Field(default="linear", description="the encoder's input tone: 'linear' (the paper) "
                                                                "or 'log' (meshpose.model.encoder.tone_mapped)")
    frame: Literal["instance", "learned", "object"] = Field(
        default="learned", description="the frame its mesh lives in: 'instance' (train: one frame per instance), "
                                       "'learned' (merge: the anchor instance's frame, aligned to an object frame "
                                       "by one annotated image) or 'object' (the data set's frame: upper bound, "
                                       "few-shot)")

"""prepare's image table and segment's table of crops."""

from __future__ import annotations

import numpy as np

from schemas.npz import read_npz
from schemas.parquet import ArtifactError, read_rows
from schemas.prepare import ImageRow
from schemas.segment import CROP_NPZ, SegmentRow
from stages.base import Workspace

__all__ = ['images', 'segments', 'training_segments', 'input_photos', 'resized_photo']


def images(ws: Workspace) -> list[ImageRow]:
    """prepare's image table (train and test rows)."""
    return read_rows(ws.stage_dir("prepare") / "images.parquet", ImageRow)


def segments(ws: Workspace) -> list[SegmentRow]:
    """segment's table: one row per image, rejected ones included."""
    return read_rows(ws.stage_dir("segment") / "segments.parquet", SegmentRow)


def training_segments(ws: Workspace) -> list[SegmentRow]:
    """The training images segment kept (status ok)."""
    return [r for r in segments(ws) if r.split == "train" and r.status == "ok"]


def input_photos(ws: Workspace, object_ids: list[str], size: int | None = None) -> dict[str, np.ndarray]:
    """{object id: its segmented training photo (segment's crop, the generator's input)}, (S, S, 3) uint8 RGB on
    white in the framing of its generated views; resized to (size, size) when given (stack_views resizes to its
    views' size itself)."""
    by_id = {r.image_id: r for r in training_segments(ws)}
    photos = {}
    for oid in object_ids:
        row = by_id.get(oid)
        if row is None or row.crop_path is None:
            raise ArtifactError(f"{ws.stage_dir('segment') / 'segments.parquet'}: no kept crop for {oid}, whose "
                                "view set exists; rerun segment")
        crop = read_npz(ws.resolve(row.crop_path), CROP_NPZ)["image"]
        photos[oid] = crop if size is None else resized_photo(crop, size)
    return photos


def resized_photo(photo: np.ndarray, size: int) -> np.ndarray:
    """(S', S', 3) uint8 → (size, size, 3) uint8, area-averaged: an input photo at its views' size."""
    import cv2

    return cv2.resize(photo, (size, size), interpolation=cv2.INTER_AREA)

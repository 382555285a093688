"""prepare's image table and segment's table of crops."""

from __future__ import annotations

from schemas.parquet import read_rows
from schemas.prepare import ImageRow
from schemas.segment import SegmentRow
from stages.base import Workspace

__all__ = ['images', 'segments', 'training_segments']


def images(ws: Workspace) -> list[ImageRow]:
    """prepare's image table (train and test rows)."""
    return read_rows(ws.stage_dir("prepare") / "images.parquet", ImageRow)


def segments(ws: Workspace) -> list[SegmentRow]:
    """segment's table: one row per image, rejected ones included."""
    return read_rows(ws.stage_dir("segment") / "segments.parquet", SegmentRow)


def training_segments(ws: Workspace) -> list[SegmentRow]:
    """The training images segment kept (status ok)."""
    return [r for r in segments(ws) if r.split == "train" and r.status == "ok"]

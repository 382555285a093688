"""prepare's hidden ground truth (``artifacts/prepare/hidden/``): read by generate's emulator, upper_bound, evaluate
(through the test set) and the few-shot protocol's k annotations — never by train or merge."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from schemas.npz import read_npz
from schemas.parquet import read_rows
from schemas.prepare import SHAPE_NPZ, GtPoseRow, HiddenInstanceRow
from schemas.segment import CROP_NPZ, SegmentRow
from stages.base import ConfigError, Workspace

__all__ = ['HiddenInstance', 'HiddenTruth', 'has_hidden_shapes', 'annotations']


@dataclass(frozen=True)
class HiddenInstance:
    """What the emulator needs to play Zero-1-to-3 for one training image (hidden ground truth).

    shape: the instance (meshpose.synth.Shape, object frame); pose: (a₀, e₀, θ₀) radians of the input camera;
    focal_px: the input's effective focal length at the view size (Zero-1-to-3 keeps the input's camera);
    distance: its camera distance, object units."""

    shape: Any
    pose: np.ndarray
    focal_px: float
    distance: float


def has_hidden_shapes(ws: Workspace) -> bool:
    """Whether prepare kept the hidden shapes (synthetic sources; real data has none)."""
    return (ws.hidden_dir("prepare") / "shapes").is_dir() and (ws.hidden_dir("prepare") / "instances.parquet").is_file()


class HiddenTruth:
    """prepare's hidden tables (ground-truth poses and photo cameras), read once: generate's emulator and
    upper_bound play Zero-1-to-3 with them."""

    def __init__(self, ws: Workspace):
        self.ws = ws
        self.hidden = ws.hidden_dir("prepare")
        self.gt = {r.image_id: r for r in read_rows(self.hidden / "gt_poses.parquet", GtPoseRow)}
        self.cameras = {r.image_id: r for r in read_rows(self.hidden / "instances.parquet", HiddenInstanceRow)}

    def instance(self, row: SegmentRow, view_size: int, category: str) -> HiddenInstance:
        """One segmented training image's shape, input pose and camera, the focal length rescaled from the
        photo through segment's crop to ``view_size`` pixels."""
        from meshpose.synth import Shape

        g, cam = self.gt[row.image_id], self.cameras[row.image_id]
        crop_size = read_npz(self.ws.resolve(row.crop_path), CROP_NPZ)["image"].shape[0]
        arrays = read_npz(self.hidden / "shapes" / f"{cam.shape_id}.npz", SHAPE_NPZ)
        return HiddenInstance(Shape(name=cam.shape_id, category=category, **arrays),
                              np.radians([g.azimuth_deg, g.elevation_deg, g.theta_deg]),
                              cam.focal_px * row.crop_scale * view_size / crop_size, g.distance)


def annotations(ws: Workspace, image_ids: list[str]) -> dict[str, GtPoseRow]:
    """The ground-truth pose rows of exactly ``image_ids`` (the few-shot protocol's annotated images)."""
    wanted = set(image_ids)
    rows = {r.image_id: r for r in read_rows(ws.hidden_dir("prepare") / "gt_poses.parquet", GtPoseRow)
            if r.image_id in wanted}
    missing = sorted(wanted - set(rows))
    if missing:
        raise ConfigError(f"no ground-truth pose for annotated image(s) {missing[:5]}")
    return rows

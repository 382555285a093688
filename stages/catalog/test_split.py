"""The held-out test images as one typed object, with their ground truth (evaluate and the annotated protocols)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from schemas.npz import read_npz
from schemas.parquet import ArtifactError, read_rows
from schemas.prepare import GtPoseRow, HiddenInstanceRow
from schemas.segment import CROP_NPZ, SegmentRow
from stages.base import Workspace
from stages.catalog.images import images, segments

__all__ = ['KnownCamera', 'TestImage', 'TestSet', 'test_set']


@dataclass(frozen=True)
class KnownCamera:
    """The annotation's object centre and scale in a test photo (the paper's and NeMo's evaluation protocol).

    centre: (u, v) original pixels where the object's origin projects; pixels_per_unit: the photo camera's
    focal / distance (synthetic world), or None for real data, whose scale comes from the box's long side
    (``box_long_side`` pixels) fitted like a training crop."""

    centre: tuple[float, float]
    pixels_per_unit: float | None = None
    box_long_side: float | None = None

    def crop_scale(self, camera) -> float:
        """Original → crop scale that shows the object as the virtual camera would."""
        from meshpose.inference.locate import CROP_FIT

        if self.pixels_per_unit is not None:
            return (camera.focal_px / camera.distance) / self.pixels_per_unit
        return CROP_FIT * camera.image_size / self.box_long_side


@dataclass(frozen=True)
class TestImage:
    """One test image: its file, ground truth, the annotation's camera and segment's row for it."""

    image_id: str
    path: Path
    rotation: np.ndarray  # (3, 3) float64, object frame → camera
    azimuth_deg: float
    known: KnownCamera
    segment: SegmentRow | None  # None when segment did not see it
    segment_crop: Path | None = None  # segment's crop NPZ (image and mask), resolved; None when rejected

    def load(self) -> np.ndarray:
        """(H, W, 3) uint8 RGB, as segment read it."""
        from meshpose.imageio import read_image_rgb

        return read_image_rgb(self.path).image

    @property
    def segmented(self) -> bool:
        return self.segment is not None and self.segment.status == "ok"

    def segment_mask(self, transform, size: int | tuple[int, int]) -> np.ndarray | None:
        """segment's object mask in a crop made by ``transform`` (a ``CropTransform``, original → crop) of side
        ``size`` (or (rows, cols); the identity transform and the photo's shape give it in original pixels), (size,
        size) bool; None when segment kept no mask for the image."""
        from meshpose.backends.crop import CropTransform, warp_mask

        if not self.segmented or self.segment_crop is None or self.segment.crop_scale is None:
            return None
        mask = read_npz(self.segment_crop, CROP_NPZ)["mask"]
        to_original = CropTransform(self.segment.crop_scale, self.segment.crop_offset_u or 0.0,
                                    self.segment.crop_offset_v or 0.0).inverse()
        return warp_mask(mask, to_original.then(transform), size)


@dataclass(frozen=True)
class TestSet:
    """The held-out test images of a workspace, in image order (reads hidden ground truth: evaluate only)."""

    category: str
    images: tuple[TestImage, ...]

    @property
    def ids(self) -> list[str]:
        return [t.image_id for t in self.images]

    @property
    def rotations(self) -> np.ndarray:
        """(N, 3, 3) float64 ground-truth rotations."""
        return np.stack([t.rotation for t in self.images]) if self.images else np.zeros((0, 3, 3))

    @property
    def azimuth_deg(self) -> np.ndarray:
        return np.array([t.azimuth_deg for t in self.images])

    def __len__(self) -> int:
        return len(self.images)

    def known_crops(self, camera) -> np.ndarray:
        """(N, S, S, 3) uint8: each photo cropped at the annotation's centre and scale so that the object appears
        as the virtual ``camera`` would see it (white outside the photo)."""
        from meshpose.backends.crop import centred_crop

        S = camera.image_size
        return np.stack([centred_crop(t.load(), t.known.centre, t.known.crop_scale(camera), S)[0]
                         for t in self.images]) if self.images else np.zeros((0, S, S, 3), np.uint8)

    def known_masks(self, camera) -> list[np.ndarray | None]:
        """segment's mask of each image in its :meth:`known_crops` frame, (S, S) bool, or None where segment
        rejected the image."""
        from meshpose.backends.crop import centred_transform

        S = camera.image_size
        return [t.segment_mask(centred_transform(t.known.centre, t.known.crop_scale(camera), S), S)
                for t in self.images]


def test_set(ws: Workspace, category: str, max_images: int | None = None) -> TestSet:
    """The test split with its ground truth, the annotation's camera (synthetic: the hidden photo camera; real
    data: the box) and segment's row for each image."""
    rows = [r for r in images(ws) if r.split == "test"]
    rows = rows[:max_images] if max_images else rows
    hidden = ws.hidden_dir("prepare")
    gt = {r.image_id: r for r in read_rows(hidden / "gt_poses.parquet", GtPoseRow)}
    cams = {r.image_id: r for r in read_rows(hidden / "instances.parquet", HiddenInstanceRow)} \
        if (hidden / "instances.parquet").exists() else {}
    segs = {r.image_id: r for r in segments(ws)} if (ws.stage_dir("segment") / "segments.parquet").exists() else {}
    out = []
    for row in rows:
        g = gt.get(row.image_id)
        if g is None:
            raise ArtifactError(f"{hidden / 'gt_poses.parquet'}: no ground truth for test image {row.image_id}")
        cam = cams.get(row.image_id)
        if cam is not None:
            known = KnownCamera((cam.principal_u, cam.principal_v), pixels_per_unit=cam.focal_px / g.distance)
        elif row.box is not None:
            x0, y0, x1, y1 = row.box
            known = KnownCamera(((x0 + x1) / 2, (y0 + y1) / 2), box_long_side=max(x1 - x0, y1 - y0))
        else:
            raise ArtifactError(f"{ws.stage_dir('prepare') / 'images.parquet'}: test image {row.image_id} has "
                                "neither a photo camera nor a box")
        seg = segs.get(row.image_id)
        crop = ws.resolve(seg.crop_path) if seg is not None and seg.crop_path is not None else None
        out.append(TestImage(row.image_id, ws.resolve(row.path), np.reshape(g.rotation, (3, 3)).astype(np.float64),
                             g.azimuth_deg, known, seg, crop))
    return TestSet(category, tuple(out))

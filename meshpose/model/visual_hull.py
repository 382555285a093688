"""The robust visual hull of a view set at known poses: carve a voxel grid with the silhouettes, measure how well
it explains them, and read the object's size off it.

Rotations are object (or instance) frame → camera of the virtual camera (``x_cam = R·X + (0, 0, −D)``, principal
point (S/2, S/2), ``meshpose.geometry.torch_pose.project_centred_t``). A voxel survives when it projects
inside at least ``keep_fraction`` of the silhouettes of the views whose frame it falls in ("robust": a few wrong
views do not carve the object away; a view that cuts the object off at its border does not carve what lies beyond
it), and inside the frame of at least :data:`MIN_SEEN_FRACTION` of the views. Used by
the orbit calibration (``meshpose.model.orbit_calibration``) and by the few-shot protocol's scale of annotated
view sets (:func:`known_pose_scale`).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from meshpose.geometry.torch_pose import project_centred_t

__all__ = ["MIN_SEEN_FRACTION", "VisualHull", "hull_extent", "hull_points", "hulls_by_group", "known_pose_scale"]

MIN_SEEN_FRACTION = 0.5  # a voxel outside the frame of most views is not bounded by them: carved


class VisualHull:
    """Voxel carving and reprojection for one view set at a fixed virtual camera.

    masks: (M, S', S') bool silhouettes (resampled to ``image_size`` when S' differs); the voxel grid spans
    ``[−extent, extent]³`` object units with ``grid`` voxels per side; ``low_res`` is the side of the
    silhouettes compared in :meth:`consistency`.
    """

    def __init__(self, masks: np.ndarray, image_size: int, focal_px: float, distance: float, grid: int = 28,
                 extent: float = 0.9, low_res: int = 32):
        self.S, self.f, self.d = int(image_size), float(focal_px), float(distance)
        m = torch.as_tensor(np.asarray(masks, bool))
        if m.shape[-1] != self.S:
            m = F.interpolate(m[:, None].float(), size=(self.S, self.S), mode="nearest")[:, 0] > 0.5
        self.masks = m  # (M, S, S) bool
        self._flat_masks = m.reshape(-1)
        self.low_res = int(low_res)
        self.low = F.adaptive_avg_pool2d(m[:, None].float(), self.low_res)[:, 0] > 0.5  # (M, L, L)
        axis = torch.linspace(-extent, extent, grid, dtype=torch.float64)
        self.voxels = torch.stack(torch.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)
        self.voxels32 = self.voxels.to(torch.float32)  # projections in float32: twice as fast, pixels exact enough

    def _project(self, R: torch.Tensor, scale: float) -> torch.Tensor:
        """(M, N, 2) pixel coordinates (centres at +0.5) of the voxels, the focal length × ``scale``."""
        return project_centred_t(self.voxels32, R.to(torch.float32), self.f * scale, self.d, self.S)[0]

    def hull(self, R: torch.Tensor, scale: float, keep_fraction: float) -> tuple[torch.Tensor, torch.Tensor]:
        """(voxels kept (N,) bool, their projections (M, N, 2)) of the robust visual hull."""
        uv = self._project(R, scale)
        S = self.S
        cols, rows = torch.floor(uv[..., 0]).long(), torch.floor(uv[..., 1]).long()
        inside_img = (cols >= 0) & (cols < S) & (rows >= 0) & (rows < S)
        # one gather of clamped indices, then the inside-the-image test: no boolean-indexed temporaries
        flat = torch.arange(len(R))[:, None] * (S * S) + rows.clamp(0, S - 1) * S + cols.clamp(0, S - 1)
        inside = (self._flat_masks[flat] & inside_img).sum(0)
        seen = inside_img.sum(0)
        # a view cannot carve what falls outside its frame (a generated view may cut the object off at the border)
        kept = (inside >= keep_fraction * seen) & (seen >= MIN_SEEN_FRACTION * len(R)) & (seen > 0)
        return kept, uv

    def consistency(self, R: torch.Tensor, scale: float, keep_fraction: float) -> float:
        """Mean IoU of each view's silhouette with the reprojected robust hull (low resolution)."""
        hull, uv = self.hull(R, scale, keep_fraction)
        M = len(R)
        if not hull.any():
            return 0.0
        cell = self.S / self.low_res
        lc, lr = torch.floor(uv[:, hull, 0] / cell).long(), torch.floor(uv[:, hull, 1] / cell).long()
        ok = (lc >= 0) & (lc < self.low_res) & (lr >= 0) & (lr < self.low_res)
        occupancy = torch.zeros(M, self.low_res * self.low_res, dtype=torch.bool)
        flat = (lr * self.low_res + lc).clamp(0, self.low_res ** 2 - 1)
        hidx = torch.arange(M)[:, None].expand_as(flat)
        occupancy[hidx[ok], flat[ok]] = True
        occupancy = occupancy.view(M, self.low_res, self.low_res)
        inter = (occupancy & self.low).sum((1, 2)).float()
        union = (occupancy | self.low).sum((1, 2)).float().clamp(min=1)
        return float((inter / union).mean())


def hull_extent(hull: VisualHull, rotations: torch.Tensor, keep_fraction: float) -> float:
    """Longest side of the robust hull's bounding box (object units at the virtual camera), one voxel added;
    1.0 when nothing survives."""
    kept, _ = hull.hull(rotations, 1.0, keep_fraction)
    if not kept.any():
        return 1.0
    pts = hull.voxels[kept]
    voxel = float(hull.voxels[1, 2] - hull.voxels[0, 2])
    return float((pts.max(0).values - pts.min(0).values).max()) + voxel


def hull_points(masks: np.ndarray, rotations, image_size: int, focal_px: float, distance: float, grid: int = 40,
                extent: float = 0.6, keep_fraction: float = 0.9) -> np.ndarray:
    """Centres of the robust visual hull's voxels: the shape a view set's silhouettes carve at known poses.

    Args:
        masks: (M, S', S') bool silhouettes; rotations: (M, 3, 3) frame → camera of the virtual camera
            (image_size, focal_px, distance).
        grid, extent: ``grid`` voxels per side over ``[−extent, extent]³`` (object units; 0.6 holds a unit object
            with a margin); keep_fraction: a voxel is kept inside at least this share of the silhouettes.
    Returns:
        (P, 3) float64 points in the rotations' frame, P ≥ 0.
    """
    hull = VisualHull(masks, image_size, focal_px, distance, grid=grid, extent=extent)
    kept, _ = hull.hull(torch.as_tensor(np.asarray(rotations, np.float64)), 1.0, keep_fraction)
    return hull.voxels[kept].numpy()


def hulls_by_group(masks: np.ndarray, rotations, groups: np.ndarray, image_size: int, focal_px: float,
                   distance: float) -> list[np.ndarray]:
    """:func:`hull_points` of each view set in a stack: masks (M, S', S') bool, rotations (M, 3, 3), groups (M,)
    int (the view set of each mask; negative = left out). Returns one (P_g, 3) float64 array per group present,
    in ascending group order."""
    groups = np.asarray(groups)
    rotations = np.asarray(rotations)
    return [hull_points(masks[groups == g], rotations[groups == g], image_size, focal_px, distance)
            for g in np.unique(groups[groups >= 0])]


def known_pose_scale(masks: np.ndarray, rotations, image_size: int, focal_px: float, distance: float,
                     grid: int = 28, keep_fraction: float = 0.9, object_extent: float = 1.0) -> float:
    """Apparent size s of a view set relative to the virtual camera, from its silhouettes at known poses.

    The hull's longest side over the category's unit extent (views are s times larger than the camera
    predicts), in two passes: a ±0.9 box, then a box fitted to the first hull. Fewer than 3 views cannot bound
    the depth: returns 1.

    Args:
        masks: (M, S', S') bool silhouettes; rotations: (M, 3, 3) object frame → camera.
        image_size, focal_px, distance: the virtual camera.
    """
    if len(masks) < 3:
        return 1.0
    R = torch.as_tensor(np.asarray(rotations, np.float64))
    coarse = VisualHull(masks, image_size, focal_px, distance, grid=grid, extent=0.9)
    scale = hull_extent(coarse, R, keep_fraction) / object_extent
    fine = VisualHull(masks, image_size, focal_px, distance, grid=grid, extent=min(0.9, 0.65 * max(scale, 0.3)))
    return hull_extent(fine, R, keep_fraction) / object_extent

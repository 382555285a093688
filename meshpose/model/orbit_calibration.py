"""Per-instance calibration of the input camera from a view set's silhouettes (an improvement over the paper).

The paper sets P_y = I: every generated view gets the LookAt pose (Δaz, Δel) in an instance frame whose "up" is
the input camera's up. Zero-1-to-3 really orbits about the object's up axis from the input camera at elevation
e₀ (and keeps its roll θ₀), so for e₀ ≠ 0 the nominal poses are wrong by up to tens of degrees and every instance
frame is tilted differently. It also keeps the input's apparent scale, which the fixed virtual camera
does not know.

Here (e₀, θ₀, s) are estimated from the views alone: for a candidate, the views' poses are the true orbit
``R(Δaz, e₀ + Δel, θ₀)`` in an *upright* instance frame (z = the object's up, azimuth 0 = the input camera), and
the candidate is scored by how consistent the silhouettes are under those poses: carve a voxel grid with all
silhouettes (robustly: a voxel survives when inside ≥ ``keep_fraction`` of them), reproject the surviving voxels
into every view and measure the IoU with that view's silhouette. Correct poses make the silhouettes agree.
No ground truth is read; only the generated images and their requested offsets.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from meshpose.geometry.torch_pose import pascal_pose_to_rotmat_t
from meshpose.model.visual_hull import VisualHull, hull_extent, known_pose_scale

__all__ = ["OrbitCalibration", "view_silhouettes", "orbit_rotations", "silhouette_consistency", "calibrate_orbit",
           "calibrate_view_sets", "annotated_view_set", "rescale_views"]


@dataclass(frozen=True)
class OrbitCalibration:
    """Estimated input camera of one view set.

    elevation_deg, theta_deg: the input camera's elevation and roll in the upright instance frame (degrees);
    scale: apparent size relative to the virtual camera (views are ``scale`` times larger than it predicts);
    score: mean silhouette IoU at the estimate, in [0, 1]; nominal_score: the same at (0, 0, 1), the paper's P_y = I.
    """

    elevation_deg: float
    theta_deg: float
    scale: float
    score: float
    nominal_score: float


def view_silhouettes(images: np.ndarray, white_threshold: int = 245) -> np.ndarray:
    """(M, S, S, 3) uint8 views on white → (M, S, S) bool object masks (any channel below the threshold)."""
    return (np.asarray(images) < white_threshold).any(axis=-1)


def orbit_rotations(deltas_deg: np.ndarray, elevation0_deg: float, theta0_deg: float,
                    azimuth0_deg: float = 0.0) -> torch.Tensor:
    """Rotations of the views on Zero-1-to-3's orbit from an input camera at (a₀, e₀, θ₀):
    ``R(a₀ + Δaz, clip(e₀ + Δel, ±89°), θ₀)`` (Zero-1-to-3's polar angle cannot pass the pole).

    With a₀ = 0 (default) the frame is the upright instance frame (azimuth 0 = the input camera); with an
    annotated input pose it is the object frame (the few-shot protocol's annotated view sets).
    deltas_deg: (M, 2) [Δaz, Δel] degrees. Returns (M, 3, 3) float64.
    """
    d = torch.as_tensor(np.radians(np.asarray(deltas_deg, np.float64))).reshape(-1, 2)
    e = d[:, 1] + np.radians(elevation0_deg)
    e = e.clamp(-np.radians(89.0), np.radians(89.0))
    return pascal_pose_to_rotmat_t(d[:, 0] + np.radians(azimuth0_deg), e, torch.full_like(e, np.radians(theta0_deg)))


def silhouette_consistency(masks: np.ndarray, deltas_deg: np.ndarray, elevation0_deg: float, theta0_deg: float,
                           scale: float, image_size: int, focal_px: float, distance: float,
                           keep_fraction: float = 0.9) -> float:
    """Mean IoU between each view's silhouette and the reprojected robust visual hull, for one candidate."""
    carver = VisualHull(masks, image_size, focal_px, distance)
    return carver.consistency(orbit_rotations(deltas_deg, elevation0_deg, theta0_deg), scale, keep_fraction)


def calibrate_orbit(masks: np.ndarray, deltas_deg: np.ndarray, image_size: int, focal_px: float, distance: float,
                    elevation_range_deg: tuple[float, float] = (-30.0, 60.0), theta_range_deg: float = 20.0,
                    keep_fraction: float = 0.9, object_extent: float = 1.0, grid: int = 28) -> OrbitCalibration:
    """Search (e₀, θ₀) maximising :func:`silhouette_consistency`, then the scale from the hull's size.

    Silhouette consistency barely depends on the scale (a larger object further away casts nearly the same
    silhouettes), so the scale is set by the category's unit-extent convention instead: s = hull extent /
    ``object_extent``. Two passes: a coarse grid in a wide voxel box (±0.9), then finer angle steps in a box
    fitted to the first pass's hull (finer voxels, a sharper scale).

    masks: (M, S', S') bool silhouettes of the views (any S', resampled to ``image_size``); deltas_deg: (M, 2)
    requested [Δaz, Δel]; image_size, focal_px, distance: the virtual camera the poses are meant for.
    """
    def search(carver: VisualHull, elevations, thetas, e: float, t: float, cache: dict) -> tuple[float, float]:
        def score(e_: float, t_: float) -> float:
            key = (round(e_, 3), round(t_, 3))
            if key not in cache:
                cache[key] = carver.consistency(orbit_rotations(deltas_deg, e_, t_), 1.0, keep_fraction)
            return cache[key]

        e = float(max(elevations, key=lambda c: score(float(c), t)))
        t = float(max(thetas, key=lambda c: score(e, float(c))))
        return e, t

    coarse = VisualHull(masks, image_size, focal_px, distance, grid=grid, extent=0.9)
    coarse_cache: dict = {}
    e, t = search(coarse, np.arange(elevation_range_deg[0], elevation_range_deg[1] + 1e-9, 10.0),
                  np.arange(-theta_range_deg, theta_range_deg + 1e-9, 10.0), 0.0, 0.0, coarse_cache)
    scale = hull_extent(coarse, orbit_rotations(deltas_deg, e, t), keep_fraction) / object_extent
    fine = VisualHull(masks, image_size, focal_px, distance, grid=grid, extent=min(0.9, 0.65 * max(scale, 0.3)))
    fine_cache: dict = {}
    for e_step, t_step in ((2.5, 5.0), (1.25, 2.5)):
        e, t = search(fine, np.arange(e - 4 * e_step, e + 4 * e_step + 1e-9, e_step),
                      np.arange(t - 2 * t_step, t + 2 * t_step + 1e-9, t_step), e, t, fine_cache)
    scale = hull_extent(fine, orbit_rotations(deltas_deg, e, t), keep_fraction) / object_extent
    nominal = fine.consistency(orbit_rotations(deltas_deg, 0.0, 0.0), 1.0, keep_fraction)
    return OrbitCalibration(e, t, scale, fine_cache[(round(e, 3), round(t, 3))], nominal)


def calibrate_view_sets(object_ids: Sequence[str], load: Callable[[str], tuple[np.ndarray, np.ndarray]],
                        camera) -> dict:
    """:func:`calibrate_orbit` of many view sets, with a progress bar.

    ``load(object_id)`` → (views (M, S, S, 3) uint8 on white, requested deltas (M, 2) degrees); ``camera`` the
    virtual one (image_size, focal_px, distance). Returns {object_id: schemas.train.CalibrationRow}."""
    from meshpose.progress import progress_bar
    from schemas.train import CalibrationRow

    out = {}
    with progress_bar("calibrate input cameras", total=len(object_ids)) as advance:
        for oid in object_ids:
            views, deltas = load(oid)
            c = calibrate_orbit(view_silhouettes(views), deltas, camera.image_size, camera.focal_px, camera.distance)
            out[oid] = CalibrationRow(object_id=oid, elevation_deg=c.elevation_deg, theta_deg=c.theta_deg,
                                      scale=c.scale, score=c.score, nominal_score=c.nominal_score)
            advance()
    return out


def annotated_view_set(views: np.ndarray, deltas_deg: np.ndarray, pose_deg, camera, rescale: bool = True):
    """An annotated image's view set in the object frame (the few-shot protocol): the views' rotations on the
    nominal orbit from the annotated input pose (a₀, e₀, θ₀) degrees — the true orbit without knowledge of the
    generator's noise — and the views zoomed by 1/s, s from their silhouettes at those poses
    (``meshpose.model.visual_hull.known_pose_scale``) when ``rescale``.

    Returns (views (M, S, S, 3) uint8, rotations (M, 3, 3) float32 object frame → camera, s)."""
    a0, e0, t0 = (float(x) for x in pose_deg)
    R = orbit_rotations(deltas_deg, e0, t0, a0).numpy()
    s = known_pose_scale(view_silhouettes(views), R, camera.image_size, camera.focal_px, camera.distance) \
        if rescale else 1.0
    return rescale_views(views, s), R.astype(np.float32), s


def rescale_views(images: np.ndarray, scale: float) -> np.ndarray:
    """Zoom (M, S, S, 3) uint8 views about their centre by ``1/scale`` (white border), so an object that appears
    ``scale`` times too large matches the virtual camera."""
    import cv2

    if abs(scale - 1.0) < 1e-6:
        return images
    z = 1.0 / scale
    S = images.shape[1]
    c = S / 2 - 0.5  # OpenCV indexes pixel centres at integers
    M = np.array([[z, 0, (1 - z) * c], [0, z, (1 - z) * c]])
    return np.stack([cv2.warpAffine(im, M, (S, S), flags=cv2.INTER_AREA if z < 1 else cv2.INTER_LINEAR,
                                    borderMode=cv2.BORDER_CONSTANT, borderValue=(255, 255, 255)) for im in images])

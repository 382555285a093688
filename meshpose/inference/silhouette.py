"""The search's silhouette term (an improvement over the paper): how well the category's carved hulls, posed by a
hypothesis, cover the object's mask in the test crop.

The neural mesh is a sphere: its render-and-compare score sees the features (paint and context), never the shape,
and in the hard world most remaining errors are front/back flips whose score is within a few hundredths of the
right pose's. The instances' visual hulls (carved by merge from their generated views, aligned into the category
frame; by upper_bound from exact views at true poses) carry the shape: a car's cabin sits behind its middle and
its bonnet is longer than its boot, so a flipped or tilted hypothesis projects them onto the wrong pixels.

Each of the search's top-k hypotheses gets ``score + weight · agreement``, agreement = the mean over hulls of the IoU
between the hull's projection and the mask, both on a coarse ``cells`` × ``cells`` grid (a hull is a cloud of voxel
centres: coarse cells make its splat solid, and forgive the hulls' differences from the photographed object). Only
the top-k are rescored, so the term reorders hypotheses the features already found; it adds no new ones (their
half-turn twins were tried and lost: a twin's silhouette is the mirror image, which often fits a side view as
well). Numpy only, so the exported estimator runs the same code.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

import cv2
import numpy as np

from meshpose.geometry.pose import project_points

__all__ = ["DEFAULT_CELLS", "mask_cells", "hull_silhouettes", "silhouette_agreement", "rescored_by_silhouette"]

DEFAULT_CELLS = 48  # the grid side the weight was chosen at (BENCHMARKS.md, "a silhouette term")


def mask_cells(mask: np.ndarray, cells: int = DEFAULT_CELLS) -> np.ndarray:
    """(S, S) bool object mask in the crop → (cells, cells) bool: a cell is set when over half its area is."""
    area = cv2.resize(np.asarray(mask, np.float32), (cells, cells), interpolation=cv2.INTER_AREA)
    return area > 0.5


def hull_silhouettes(points: np.ndarray, rotations: np.ndarray, camera, cells: int = DEFAULT_CELLS) -> np.ndarray:
    """The cells a hull's points fall in, per pose.

    Args:
        points: (P, 3) float hull points, the model's frame, object units. rotations: (n, 3, 3) model frame → camera.
        camera: the virtual camera (``image_size`` S, ``focal_px``, ``distance``; ``x_cam = R·X + (0, 0, −D)``).
    Returns:
        (n, cells, cells) bool.
    """
    R = np.asarray(rotations, np.float64).reshape(-1, 3, 3)
    S = float(camera.image_size)
    t = np.zeros((len(R), 3))
    t[:, 2] = -float(camera.distance)
    uv, _ = project_points(np.broadcast_to(np.asarray(points, np.float64), (len(R), len(points), 3)), R, t,
                           float(camera.focal_px), (S / 2.0, S / 2.0))
    cell = np.floor(uv * (cells / S)).astype(np.int64)
    inside = ((cell >= 0) & (cell < cells)).all(-1)
    out = np.zeros((len(R), cells * cells), bool)
    pose = np.broadcast_to(np.arange(len(R))[:, None], inside.shape)
    out[pose[inside], cell[..., 1][inside] * cells + cell[..., 0][inside]] = True
    return out.reshape(len(R), cells, cells)


def silhouette_agreement(hulls: Sequence[np.ndarray], rotations: np.ndarray, mask: np.ndarray, camera,
                         cells: int = DEFAULT_CELLS) -> np.ndarray:
    """(n,) float64 in [0, 1]: for each pose, the mean over ``hulls`` (H arrays (P_i, 3)) of the IoU between the
    hull's silhouette and ``mask`` (S, S) bool, on the coarse grid. 0 for no hulls."""
    target = mask_cells(mask, cells)
    R = np.asarray(rotations, np.float64).reshape(-1, 3, 3)
    ious = []
    for points in hulls:
        if len(points) == 0:
            continue
        sil = hull_silhouettes(points, R, camera, cells)
        inter = (sil & target).sum((1, 2))
        union = (sil | target).sum((1, 2))
        ious.append(inter / np.maximum(union, 1))
    return np.mean(ious, axis=0) if ious else np.zeros(len(R))


def rescored_by_silhouette(hypotheses: list, hulls: Sequence[np.ndarray] | None, mask: np.ndarray | None, camera,
                           weight: float, cells: int = DEFAULT_CELLS) -> list:
    """The hypotheses (PoseHypothesis, the model's frame) with ``score + weight · agreement``, best first.

    Unchanged when ``weight`` is 0, there are no hulls or no mask, or the mask is empty."""
    if weight <= 0 or not hulls or mask is None or not np.any(mask) or not hypotheses:
        return hypotheses
    agreement = silhouette_agreement(hulls, np.stack([h.rotation for h in hypotheses]), mask, camera, cells)
    rescored = [replace(h, score=float(h.score + weight * a)) for h, a in zip(hypotheses, agreement, strict=True)]
    return sorted(rescored, key=lambda h: -h.score)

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

:func:`refined_by_silhouette` then moves each rescored hypothesis by a pattern search on the same sum, features'
score + ``weight`` · agreement: the search's gradient refinement climbs the features alone, which put a right
pose's hill 10–30° from the truth, where the hulls' outline against the mask still pulls.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import replace

import cv2
import numpy as np

from meshpose.arrays import to_numpy
from meshpose.geometry.pose import project_points, rotmat_to_pascal_pose
from meshpose.inference.refine import exp_so3
from meshpose.inference.search import distinct_hypotheses

__all__ = ["DEFAULT_CELLS", "mask_cells", "hull_silhouettes", "hull_box", "silhouette_agreement",
           "rescored_by_silhouette", "refined_by_silhouette"]

DEFAULT_CELLS = 48  # the grid side the weight was chosen at (BENCHMARKS.md, "a silhouette term")
# the pattern search's directions: ± each camera axis as a rotation vector (the 26 of the cube scored no better on
# validation at about 5 × the cost: BENCHMARKS.md, "a silhouette refinement")
_DIRECTIONS = np.concatenate([np.eye(3), -np.eye(3)])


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
    return _silhouettes([points], rotations, camera, cells)[:, 0].reshape(-1, cells, cells)


def hull_box(hulls: Sequence[np.ndarray], rotation: np.ndarray, camera) -> tuple[float, float, float, float] | None:
    """Where the object's box lies in the virtual camera's image when it is seen at ``rotation`` (model frame →
    camera, (3, 3)): per side, the median over ``hulls`` (H arrays (P_i, 3), the model's frame, object units) of
    each hull's projected extent, (u0, v0, u1, v1) float pixels of the S × S image (the object's origin at its
    centre, ``x_cam = R·X + (0, 0, −D)``); None when no hull has points."""
    hulls = [np.asarray(h, np.float64).reshape(-1, 3) for h in hulls if len(h)]
    if not hulls:
        return None
    S = float(camera.image_size)
    boxes = []
    for points in hulls:
        uv, _ = project_points(points, np.asarray(rotation, np.float64), np.array([0.0, 0.0, -camera.distance]),
                               camera.focal_px, np.array([S / 2.0, S / 2.0]))
        boxes.append(np.concatenate([uv.min(0), uv.max(0)]))
    return tuple(float(x) for x in np.median(np.stack(boxes), axis=0))


def _silhouettes(hulls: Sequence[np.ndarray], rotations: np.ndarray, camera, cells: int) -> np.ndarray:
    """(n, H, cells²) bool: the cells each of the H hulls' points fall in, per pose.

    All hulls' points are projected in one float32 product with every rotation stacked, (P, 3)·(3, 3n): hull by
    hull through ``project_points``' einsum it took 4.8 × as long (0.67 against 0.14 s for 78 poses of 12 hulls of
    about 4,600 points, one core). The same pinhole as ``meshpose.geometry.pose.project_points``."""
    R = np.asarray(rotations, np.float64).reshape(-1, 3, 3)
    n, H = len(R), len(hulls)
    points = np.concatenate([np.asarray(h, np.float32).reshape(-1, 3) for h in hulls])
    owner = np.repeat(np.arange(H), [len(h) for h in hulls])
    S, focal, distance = float(camera.image_size), float(camera.focal_px), float(camera.distance)
    cam = (points @ R.reshape(3 * n, 3).T.astype(np.float32)).reshape(len(points), n, 3)   # (P, n, 3): R·X
    depth = distance - cam[..., 2]
    scale = np.float32(focal * cells / S) / depth
    cu = np.floor(cam[..., 0] * scale + np.float32(cells / 2.0)).astype(np.int64)
    cv = np.floor(-cam[..., 1] * scale + np.float32(cells / 2.0)).astype(np.int64)
    inside = (cu >= 0) & (cu < cells) & (cv >= 0) & (cv < cells) & (depth > 0)
    flat = ((np.arange(n)[None, :] * H + owner[:, None]) * cells + cv) * cells + cu
    out = np.zeros(n * H * cells * cells, bool)
    out[flat[inside]] = True
    return out.reshape(n, H, cells * cells)


def silhouette_agreement(hulls: Sequence[np.ndarray], rotations: np.ndarray, mask: np.ndarray, camera,
                         cells: int = DEFAULT_CELLS) -> np.ndarray:
    """(n,) float64 in [0, 1]: for each pose, the mean over ``hulls`` (H arrays (P_i, 3)) of the IoU between the
    hull's silhouette and ``mask`` (S, S) bool, on the coarse grid. 0 for no hulls."""
    R = np.asarray(rotations, np.float64).reshape(-1, 3, 3)
    hulls = [h for h in hulls if len(h)]
    if not hulls:
        return np.zeros(len(R))
    target = mask_cells(mask, cells).reshape(-1)
    sil = _silhouettes(hulls, R, camera, cells)                                         # (n, H, cells²)
    inter = (sil & target).sum(-1)
    union = (sil | target).sum(-1)
    return (inter / np.maximum(union, 1)).mean(1)


def rescored_by_silhouette(hypotheses: list, hulls: Sequence[np.ndarray] | None, mask: np.ndarray | None, camera,
                           weight: float, cells: int = DEFAULT_CELLS) -> list:
    """The hypotheses (PoseHypothesis, the model's frame) with ``score + weight · agreement``, best first.

    Unchanged when ``weight`` is 0, there are no hulls or no mask, or the mask is empty."""
    if weight <= 0 or not hulls or mask is None or not np.any(mask) or not hypotheses:
        return hypotheses
    agreement = silhouette_agreement(hulls, np.stack([h.rotation for h in hypotheses]), mask, camera, cells)
    rescored = [replace(h, score=float(h.score + weight * a)) for h, a in zip(hypotheses, agreement, strict=True)]
    return sorted(rescored, key=lambda h: -h.score)


def refined_by_silhouette(hypotheses: list, feature_score: Callable[[np.ndarray], np.ndarray],
                          hulls: Sequence[np.ndarray] | None, mask: np.ndarray | None, camera, weight: float,
                          iterations: int, step_deg: float = 5.0, min_step_deg: float = 1.25,
                          min_separation_deg: float = 10.0, cells: int = DEFAULT_CELLS) -> list:
    """The hypotheses (PoseHypothesis, the model's frame), each moved by a pattern search on
    ``feature_score(R) + weight · agreement(R)``, with that sum as their score, best first; one that ends within
    ``min_separation_deg`` of a better one is dropped (as the search keeps its hypotheses distinct).

    Each iteration scores, for every hypothesis at once, its 6 neighbours ``exp(±δ·e_i)·R`` (turns by δ =
    ``step_deg`` about each camera axis): a hypothesis moves to its best neighbour when that raises the sum, else
    its δ halves; it stops below ``min_step_deg``, all after ``iterations`` iterations.

    feature_score: (n, 3, 3) rotations → (n,) the features' score (the search's gather score; numpy or torch out).
    Unchanged when ``iterations`` or ``weight`` is 0, or when :func:`rescored_by_silhouette` would be."""
    if iterations <= 0 or weight <= 0 or not hulls or mask is None or not np.any(mask) or not hypotheses:
        return hypotheses

    def total(R: np.ndarray) -> np.ndarray:
        flat = R.reshape(-1, 3, 3)
        return np.asarray(to_numpy(feature_score(flat)), np.float64).reshape(-1) + \
            weight * silhouette_agreement(hulls, flat, mask, camera, cells)

    R = np.stack([np.asarray(h.rotation, np.float64) for h in hypotheses])
    best = total(R)
    step = np.full(len(R), math.radians(step_deg))
    for _ in range(iterations):
        run = np.flatnonzero(step >= math.radians(min_step_deg))
        if len(run) == 0:
            break
        candidates = exp_so3(step[run, None, None] * _DIRECTIONS[None]) @ R[run][:, None]    # (m, 6, 3, 3)
        scores = total(candidates).reshape(len(run), len(_DIRECTIONS))
        pick = scores.argmax(1)
        top = scores[np.arange(len(run)), pick]
        moved = top > best[run]
        R[run[moved]] = candidates[np.flatnonzero(moved), pick[moved]]
        best[run[moved]] = top[moved]
        step[run[~moved]] /= 2.0
    refined = []
    for h, rotation, score in zip(hypotheses, R, best, strict=True):
        a, e, t = rotmat_to_pascal_pose(rotation)
        refined.append(replace(h, rotation=rotation, azimuth=float(a), elevation=float(e), theta=float(t),
                               score=float(score)))
    return distinct_hypotheses(refined, math.radians(min_separation_deg))

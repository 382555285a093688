"""An object mask from the model itself, for a crop segment gave none (a cluttered photo).

:class:`ForegroundHead` (fitted by ``meshpose.model.foreground_head``) gives each feature cell the probability
that it shows the object; the cells are coarse (stride 4: 32 × 32 for a 128-pixel crop) and the encoder's receptive
field smears the object into its surroundings, so :func:`mask_from_probabilities` only seeds OpenCV's GrabCut with
them (above ``sure`` the object, between 0.5 and ``sure`` probably the object, below ``1 − sure`` background, the
rest probably background), which snaps the outline to the photo's colour edges; of what GrabCut keeps, the
connected piece under the crop's centre (the object the crop was made for: known and box crops are centred on it)
is the mask, its holes filled. On the cluttered validation photos (seeds 0–2) the head's cells alone match the true
masks at a mean IoU of 0.50 and lose accuracy against no mask at all, with GrabCut at 0.75 and gain (BENCHMARKS.md,
"masks from the model itself"). Numpy and OpenCV only, so the exported estimator runs the same code.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from meshpose.arrays import to_numpy
from schemas.merge import read_foreground_head
from schemas.model import FOREGROUND_HEAD_FILE

__all__ = ["ForegroundHead", "foreground_head_of", "mask_from_probabilities", "centre_component"]


@dataclass(frozen=True)
class ForegroundHead:
    """p(object | cell) = σ(w·f + b) for a unit feature f.

    Attributes:
        weight: (d,) float32; bias: float.
    """

    weight: np.ndarray
    bias: float

    def probabilities(self, feature_map) -> np.ndarray:
        """(d, h, w) feature map (numpy or torch, any device) → (h, w) float32 probabilities in [0, 1]."""
        f = np.asarray(to_numpy(feature_map), np.float32)
        if f.ndim != 3 or f.shape[0] != len(self.weight):
            raise ValueError(f"feature map must be (d={len(self.weight)}, h, w), got {f.shape}")
        logits = np.tensordot(np.asarray(self.weight, np.float32), f, axes=(0, 0)) + np.float32(self.bias)
        return (1.0 / (1.0 + np.exp(-np.clip(logits, -30.0, 30.0)))).astype(np.float32)

    def mask(self, feature_map, crop: np.ndarray) -> np.ndarray | None:
        """The object's (S, S) bool mask in ``crop`` ((S, S, 3) uint8) from its (d, h, w) ``feature_map``
        (:func:`mask_from_probabilities`), or None when no cell reaches 0.5."""
        return mask_from_probabilities(self.probabilities(feature_map), crop)


def foreground_head_of(folder: str | Path, d: int) -> ForegroundHead | None:
    """A model folder's (torch or exported) :class:`ForegroundHead` for an encoder of dimension ``d``, or None
    when the folder has no ``foreground_head.npz``; ArtifactError naming the file when it is wrong."""
    head = read_foreground_head(Path(folder) / FOREGROUND_HEAD_FILE, d, missing_ok=True)
    return None if head is None else ForegroundHead(*head)


def centre_component(mask: np.ndarray) -> np.ndarray:
    """(S, S) bool → the 8-connected piece under the centre pixel (the largest piece when the centre is empty),
    holes filled; all False stays all False."""
    mask = np.asarray(mask, bool)
    count, labels, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    if count <= 1:
        return mask.copy()
    h, w = mask.shape
    keep = labels[h // 2, w // 2] or 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    piece = labels == keep
    outside = (~piece).astype(np.uint8)
    border = np.zeros((h + 2, w + 2), np.uint8)
    for seed in ((0, 0), (w - 1, 0), (0, h - 1), (w - 1, h - 1)):  # the background reaches a corner
        if outside[seed[1], seed[0]]:
            cv2.floodFill(outside, border, seed, 0)
    return piece | outside.astype(bool)


def mask_from_probabilities(probabilities: np.ndarray, crop: np.ndarray, sure: float = 0.97,
                            iterations: int = 5) -> np.ndarray | None:
    """The object's mask in a crop from the head's cell probabilities.

    Args:
        probabilities: (h, w) float in [0, 1], the head's output on the crop's feature map.
        crop: (S, S, 3) uint8 RGB, the crop the features came from.
        sure: probability above which a pixel is taken as surely the object (below 1 − sure surely background).
        iterations: GrabCut's iterations.
    Returns:
        (S, S) bool, or None when no pixel reaches 0.5 (nothing to seed the object with).
    """
    crop = np.asarray(crop)
    if crop.ndim != 3 or crop.shape[-1] != 3 or crop.dtype != np.uint8:
        raise ValueError(f"crop must be (S, S, 3) uint8, got {crop.shape} {crop.dtype}")
    size = crop.shape[:2]
    p = cv2.resize(np.asarray(probabilities, np.float32), (size[1], size[0]), interpolation=cv2.INTER_LINEAR)
    if not (p > 0.5).any():
        return None
    seeds = np.full(size, cv2.GC_PR_BGD, np.uint8)
    seeds[p > 0.5] = cv2.GC_PR_FGD
    seeds[p > sure] = cv2.GC_FGD
    seeds[p < 1.0 - sure] = cv2.GC_BGD
    background_model, object_model = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    cv2.setRNGSeed(0)  # GrabCut's k-means draws from OpenCV's global RNG: seeded, a mask depends on its inputs only
    try:
        cv2.grabCut(np.ascontiguousarray(crop[..., ::-1]), seeds, None, background_model, object_model,
                    iterations, cv2.GC_INIT_WITH_MASK)
        kept = (seeds == cv2.GC_FGD) | (seeds == cv2.GC_PR_FGD)
    except cv2.error:  # a seed map GrabCut cannot model (one class only): the head's own cells
        kept = p > 0.5
    return centre_component(kept)

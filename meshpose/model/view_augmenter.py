"""The training augmentation of a fixed set of posed views, batch by batch: one implementation for every trainer.

The neural-mesh trainer (``meshpose.model.trainer``) and the supervised baseline (``meshpose.model.supervised``)
draw the same augmentations of their views, from the same ``train`` settings, in the same order from one
generator — in-plane rotation, zoom, background texture, darker paint, then the colour jitter that
:func:`meshpose.model.augment.augment_views` draws — so that a baseline compared with the method sees the images the
method sees. An augmentation that is off draws nothing, so turning one on changes no other's draws.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from meshpose.model.augment import (
    augment_views,
    images_to_tensor,
    random_inplane_angles,
    random_paint_ratios,
    random_zooms,
)
from meshpose.model.backgrounds import BackgroundAugmenter, foreground_masks

__all__ = ["AugmentedBatch", "ViewAugmenter"]


@dataclass
class AugmentedBatch:
    """One augmented batch of B views.

    images: (B, 3, S, S) float32 in [0, 1] on the device; rotations: (B, 3, 3) float32 object frame → camera after
    the in-plane rotation (exact labels); angles: (B,) float32 radians on the device, the in-plane rotations; zooms:
    (B,) float32 CPU zoom factors about the image centre (the caller moves the projected vertices with
    :func:`meshpose.model.augment.zoomed_uv`), or None when ``zoom_aug`` is 0.
    """

    images: torch.Tensor
    rotations: torch.Tensor
    angles: torch.Tensor
    zooms: torch.Tensor | None


class ViewAugmenter:
    """Augmented batches of N posed views on white.

    Args:
        images: (N, S, S, 3) uint8 RGB views on white, at the training size.
        config: the ``train`` settings (``meshpose.model.trainer.TrainConfig``): ``inplane_aug_deg``, ``zoom_aug``,
            ``background_aug`` with ``background_textures`` and ``seed`` (the textures' seed is ``seed + 1``),
            ``paint_darken`` and ``color_jitter``.
        device: where the batches are made.
    """

    def __init__(self, images: np.ndarray, config, device: torch.device | str = "cpu"):
        images = np.asarray(images)
        self.config = config
        self.device = torch.device(device)
        self.images = torch.from_numpy(np.ascontiguousarray(images))   # (N, S, S, 3) uint8, CPU
        n = len(images)
        self.backgrounds = (BackgroundAugmenter(images, config.background_aug, config.background_textures,
                                                seed=config.seed + 1, device=self.device)
                            if config.background_aug > 0 and n else None)
        # (N, S, S) bool CPU: the views' objects, which the paint darkening needs (the background augmentation's
        # alpha carries them when it is on)
        self.paint_masks = (torch.from_numpy(foreground_masks(images))
                            if config.paint_darken > 0 and self.backgrounds is None and n else None)

    def __call__(self, idx: torch.Tensor, rotations: torch.Tensor, generator: torch.Generator) -> AugmentedBatch:
        """The views ``idx`` (B,) int64 with their rotations (B, 3, 3) (object frame → camera, any device),
        augmented with draws from ``generator`` (CPU)."""
        cfg, b = self.config, len(idx)
        angles = random_inplane_angles(b, cfg.inplane_aug_deg, generator).to(self.device)
        zooms = random_zooms(b, cfg.zoom_aug, generator)
        alpha, texture = self.backgrounds(idx, generator) if self.backgrounds is not None else (None, None)
        paint = random_paint_ratios(b, cfg.paint_darken, generator)
        if paint is not None and alpha is None:
            alpha = self.paint_masks[idx].to(self.device).float()
        x, R = augment_views(images_to_tensor(self.images[idx], self.device), rotations.to(self.device), angles,
                             cfg.color_jitter, generator, alpha=alpha, backgrounds=texture, zooms=zooms,
                             paint_ratios=paint)
        return AugmentedBatch(x, R, angles, zooms)

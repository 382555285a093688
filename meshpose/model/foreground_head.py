"""A foreground head: which feature cells show the object, learned from the generated views' own backgrounds.

Beyond the paper, which takes every test photo's mask from SAM. Our segment stage stands in for SAM with a
white-background threshold, and it rejects every cluttered photo, so on clutter the search's silhouette term and
its refinement (what holds white and occluded photos up) never run. The generated views are on white, so each
view's foreground is known without annotation (:func:`meshpose.model.backgrounds.foreground_masks`); composited
over procedural textures (:func:`meshpose.model.backgrounds.procedural_textures`, drawn from their own seed, not
the training's) they teach a logistic regression on the finished encoder's features which cells are the object.
The encoder is not changed: the head is fitted after training, on its frozen features, so every pose result on a
photo segment did mask stays exactly as it was.

:func:`fit_foreground_head` fits it (merge on the merged instances' views, upper_bound on its exact views);
``meshpose.inference.feature_mask`` applies it (numpy only, as the exported estimator needs) and turns its
probabilities into a pixel mask.
"""

from __future__ import annotations

import numpy as np
import torch

from meshpose.inference.feature_mask import ForegroundHead
from meshpose.model.backgrounds import BackgroundBank, foreground_masks, procedural_textures

__all__ = ["fit_foreground_head", "TEXTURE_SEED"]

TEXTURE_SEED = 7_919  # the head's textures: another draw than train.background_aug's (seed 0)


def fit_foreground_head(encoder: torch.nn.Module, views: np.ndarray, white_share: float = 0.25,
                        steps: int = 300, batch_cells: int = 65_536, seed: int = 0,
                        num_textures: int = 256, max_views: int = 1_024) -> ForegroundHead:
    """Fit the head on ``views`` composited over procedural textures.

    Args:
        encoder: the finished encoder (left unchanged; any device).
        views: (N, S, S, 3) uint8 RGB views on white at the encoder's image size.
        white_share: share of the views left on white (the head must also say white is background).
        steps: Adam steps of the logistic regression, ``batch_cells`` feature cells each.
        seed: draws the textures' placement and the cells; the textures themselves come from ``TEXTURE_SEED``.
        max_views: at most this many views, evenly spaced, are used (their features are held in memory at once:
            about 0.5 MB a view at 128 px and d = 128; the default run's 1,008 are all used).
    Returns:
        the fitted :class:`ForegroundHead`. Each cell's target is the share of its pixels on the object.
    """
    from meshpose.model.trainer import extract_features

    views = np.asarray(views)
    if views.ndim != 4 or views.shape[-1] != 3 or views.dtype != np.uint8 or len(views) == 0:
        raise ValueError(f"views must be (N ≥ 1, S, S, 3) uint8, got {views.shape} {views.dtype}")
    if not 0.0 <= white_share < 1.0:
        raise ValueError(f"white_share must be in [0, 1), got {white_share}")
    if len(views) > max_views:
        views = views[np.linspace(0, len(views) - 1, max_views).round().astype(int)]
    size = views.shape[1]
    gen = torch.Generator().manual_seed(int(seed))
    alpha = torch.from_numpy(foreground_masks(views, erode_px=0))[:, None].float()
    bank = BackgroundBank(procedural_textures(num_textures, size * 3 // 2, TEXTURE_SEED), size)
    backgrounds = bank.draw(len(views), gen)
    backgrounds[torch.rand(len(views), generator=gen) < white_share] = 1.0
    composites = alpha * (torch.from_numpy(views).permute(0, 3, 1, 2).float() / 255.0) + (1 - alpha) * backgrounds
    feats = extract_features(encoder, composites, out_device="cpu")
    n, d, h, w = feats.shape
    cells = feats.permute(0, 2, 3, 1).reshape(-1, d)
    targets = torch.nn.functional.adaptive_avg_pool2d(alpha, (h, w)).reshape(-1)
    linear = torch.nn.Linear(d, 1)
    with torch.no_grad():
        linear.weight.zero_()
        linear.bias.zero_()
    optimiser = torch.optim.Adam(linear.parameters(), lr=0.05)
    for _ in range(steps):
        pick = torch.randint(len(cells), (min(batch_cells, len(cells)),), generator=gen)
        loss = torch.nn.functional.binary_cross_entropy_with_logits(linear(cells[pick])[:, 0], targets[pick])
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    return ForegroundHead(linear.weight.detach()[0].numpy().astype(np.float32), float(linear.bias.detach()[0]))

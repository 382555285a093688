"""Contrastive vertex loss and background loss (NeMo / CoKe, paper eq. feat_loss).

For a view with visible vertex k (feature f_k sampled from the image, unit norm) of mesh y:

    logits_l = κ · f_k·θ_l                      for every vertex l of mesh y,  κ = 1/temperature
    logits_l = −1e5                             for l ∈ N_k (3-D neighbours of V_k, l ≠ k): excluded
    logits_c = κ · f_k·c + log(clutter_weight)  for every clutter feature c of the clutter bank
    (optional) the front/back twin vertex of k once more, weighted twin_weight (``twins``)
    L_fg = mean over visible (view, k) of  −log softmax(logits)[k]

The clutter offset follows NeMo's ``mask_remove_near(..., neg_weight)``: the logits matrix minus the mask,
where the mask of the clutter columns is ``−log(neg_weight)``; so each clutter feature enters the softmax
denominator as ``clutter_weight · exp(κ f_k·c)`` (NeMo ``--weight_noise 5e-3``).
The paper sums over k; we average over the visible vertices of the batch (NeMo's ``torch.mean``), which only
rescales the learning rate.

Background loss (NeMo ``loss_reg = mean(noise_sim) · 0.1``): the clutter features sampled from the current
images (with gradient) are pushed away from the vertex features of their view's mesh:
``L_bg = weight · mean_{c, l} c·θ_l``.

Clutter features come from background cells — feature-map cells wholly outside the projected mesh silhouette
(no ground-truth mask needed) — 5 per image; a FIFO :class:`ClutterBank` (2560) keeps the recent ones as
negatives.
"""

from __future__ import annotations

import math

import torch
from torch import nn

__all__ = ["EXCLUDED_LOGIT", "contrastive_vertex_loss", "background_loss", "ClutterBank",
           "sample_clutter_features"]

EXCLUDED_LOGIT = -1e5


def contrastive_vertex_loss(
    vertex_features: torch.Tensor,
    mesh_features: torch.Tensor,
    visible: torch.Tensor,
    neighbours: torch.Tensor | None = None,
    clutter: torch.Tensor | None = None,
    temperature: float = 0.07,
    clutter_weight: float = 0.005,
    twins: torch.Tensor | None = None,
    twin_weight: float = 0.0,
    view_weights: torch.Tensor | None = None,
) -> torch.Tensor:
    """L_fg, averaged over the visible vertices of the batch (weighted by their view's weight when given).

    Args:
        vertex_features: (B, K, d) float, f_k sampled from each view's feature map (carries the gradient).
        mesh_features: (B, K, d) float, θ of each view's mesh (``bank.features[mesh_ids]``); detached inside.
        visible: (B, K) bool, o_k; only visible vertices are anchors.
        neighbours: (K, K) bool, N_k without k itself (see :func:`meshpose.model.neural_mesh.vertex_neighbours`);
            True entries get the logit −1e5. None: no exclusion.
        clutter: (M, d) float clutter features (detached inside), or None / empty.
        temperature: 1/κ.
        clutter_weight: w of the clutter logit offset log(w) (NeMo 0.005); 1.0 means no offset.
        twins: (K,) int64 the front/back twin of each vertex (:func:`meshpose.model.neural_mesh.twin_vertices`);
        twin_weight: w_t ≥ 0; the twin θ_twin[k] enters the denominator (1 + w_t) times instead of once, a hard
            negative for the pose's half-turn twin. 0 (or twins None) = NeMo's loss.
        view_weights: optional (B,) float ≥ 0, each view's weight: the loss is the mean over visible (view, k)
            weighted by their view's weight (None = all 1, NeMo's mean).
    Returns:
        scalar tensor; 0 (with a graph to ``vertex_features``) when nothing is visible.
    """
    visible = visible.to(torch.bool)
    if not bool(visible.any()):
        return vertex_features.sum() * 0.0
    kappa = 1.0 / temperature
    # Only visible anchors: rows come out grouped by view (row-major nonzero), one small matmul per view.
    view_idx, vertex_idx = visible.nonzero(as_tuple=True)
    anchors = vertex_features[view_idx, vertex_idx]  # (N, d)
    counts = visible.sum(dim=1).tolist()
    theta = mesh_features.detach()
    logits = torch.cat([part @ theta[b].t() for b, part in enumerate(anchors.split(counts)) if counts[b]])
    logits = kappa * logits  # (N, K)
    if neighbours is not None and bool(neighbours.any()):
        logits = logits.masked_fill(neighbours.to(logits.device)[vertex_idx], EXCLUDED_LOGIT)
    # Cross-entropy with target k, written as logsumexp − positive so the (N, M) clutter block is never
    # concatenated to the (N, K) vertex block.
    log_norm = torch.logsumexp(logits, dim=1)
    if clutter is not None and clutter.numel() > 0:
        clutter_logits = kappa * (anchors @ clutter.detach().to(anchors.dtype).t()) + math.log(clutter_weight)
        log_norm = torch.logaddexp(log_norm, torch.logsumexp(clutter_logits, dim=1))
    if twins is not None and twin_weight > 0:
        twin_logits = logits.gather(1, twins.to(logits.device)[vertex_idx][:, None])[:, 0]
        log_norm = torch.logaddexp(log_norm, twin_logits + math.log(twin_weight))
    positive = logits.gather(1, vertex_idx[:, None])[:, 0]
    per_anchor = log_norm - positive
    if view_weights is None:
        return per_anchor.mean()
    w = view_weights.to(per_anchor.device, per_anchor.dtype)[view_idx]
    return (w * per_anchor).sum() / w.sum().clamp(min=1e-12)


def background_loss(clutter_features: torch.Tensor, mesh_features: torch.Tensor, valid: torch.Tensor | None = None,
                    weight: float = 0.1) -> torch.Tensor:
    """L_bg = weight · mean over (view, clutter c, vertex l) of c·θ_l.

    Args:
        clutter_features: (B, C, d) float, background features of each view (carry the gradient).
        mesh_features: (B, K, d) float, θ of each view's mesh; detached inside.
        valid: (B, C) bool, which clutter samples exist (images with fewer background cells); None = all.
        weight: the background-term weight (NeMo: 0.1).
    Returns:
        scalar tensor (0 when no clutter sample is valid).
    """
    # mean_l θ_l first: mean_{c,l} c·θ_l = mean_c c·(mean_l θ_l), B·C·d instead of B·C·K·d.
    mean_theta = mesh_features.detach().mean(dim=1)  # (B, d)
    sims = torch.einsum("bcd,bd->bc", clutter_features, mean_theta)
    if valid is None:
        return weight * sims.mean()
    valid = valid.to(torch.bool)
    if not bool(valid.any()):
        return clutter_features.sum() * 0.0
    return weight * sims[valid].mean()


def sample_clutter_features(feature_map: torch.Tensor, background: torch.Tensor, per_image: int,
                            generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Draw ``per_image`` distinct background cells per image and return their features.

    Args:
        feature_map: (B, d, h, w) float (unit norm over d).
        background: (B, h, w) bool, True on background cells.
        per_image: C, samples per image.
        generator: CPU torch.Generator for reproducible draws (the random scores are drawn on the CPU and moved
            to the feature map's device, so CPU and CUDA draw the same cells).
    Returns:
        features (B, C, d) with gradient to ``feature_map``; valid (B, C) bool (False where an image has fewer
        than C background cells).
    """
    batch, dim, height, width = feature_map.shape
    cells = height * width
    per_image = min(int(per_image), cells)
    scores = torch.rand(batch, cells, generator=generator).to(feature_map.device)
    bg = background.reshape(batch, cells).to(feature_map.device)
    scores = torch.where(bg, scores, torch.full_like(scores, -1.0))
    top, index = scores.topk(per_image, dim=1)
    valid = top >= 0
    flat = feature_map.reshape(batch, dim, cells)
    features = torch.gather(flat, 2, index[:, None, :].expand(batch, dim, per_image)).transpose(1, 2)
    return features, valid


class ClutterBank(nn.Module):
    """FIFO queue of clutter (background) features, the negatives of :func:`contrastive_vertex_loss`.

    Buffers: ``queue`` (size, d) float32, ``count`` / ``pointer`` (scalars). Starts empty; :attr:`features`
    returns only the filled rows, so early steps see fewer clutter negatives.
    """

    def __init__(self, size: int = 2560, d: int = 128):
        super().__init__()
        self.size = int(size)
        self.register_buffer("queue", torch.zeros(self.size, int(d)))
        self.register_buffer("count", torch.zeros((), dtype=torch.long))
        self.register_buffer("pointer", torch.zeros((), dtype=torch.long))

    @property
    def features(self) -> torch.Tensor:
        """(min(count, size), d) the stored clutter features (oldest overwritten first)."""
        return self.queue[: int(self.count)]

    @torch.no_grad()
    def push(self, features: torch.Tensor) -> None:
        """Append (N, d) features (detached), overwriting the oldest once full."""
        features = features.detach().reshape(-1, self.queue.shape[1]).to(self.queue)
        if self.size == 0 or features.shape[0] == 0:
            return
        features = features[-self.size:]
        n = features.shape[0]
        idx = (int(self.pointer) + torch.arange(n, device=self.queue.device)) % self.size
        self.queue[idx] = features
        self.pointer.fill_((int(self.pointer) + n) % self.size)
        self.count.fill_(min(int(self.count) + n, self.size))

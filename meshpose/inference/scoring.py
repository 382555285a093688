"""Scoring poses against one image: per-vertex similarity maps and the vertex-sampled render-and-compare score.

A test image's feature map F (d, h, w) (unit rows over d, from the encoder) is compared with a neural mesh
(icosphere ``vertices (K, 3)`` with unit ``features (K, d)``):

* ``similarity_maps``: S_k(p) = ⟨θ_k, F(p)⟩ for every vertex k — K maps (K, h, w), one matrix product per image
  (``padded_similarity`` keeps them flat with a one-cell zero border for the gather path).
* ``score_poses`` / ``score_rotations``: score(P) = mean over visible vertices of S_k sampled bilinearly at the
  vertex projection — the vertex-sampled version of NeMo's foreground term mean_p ⟨F_syn(p), F(p)⟩. The gather
  path reads the four corners of the zero-bordered flat array (``GatherScorer``), equal to ``grid_sample``'s value.
* ``clutter_similarity_map``: NeMo's clutter score, optionally subtracted per vertex.
"""

from __future__ import annotations

import torch
import torch.nn.functional as tnf

from meshpose.inference.gather import GatherScorer, clutter_similarity_map, padded_similarity
from meshpose.inference.grid import PoseGrid

__all__ = ["bilinear_cells", "bilinear_take", "similarity_maps", "clutter_similarity_map", "sample_maps",
           "sample_single_map", "visible_mean_score", "padded_similarity", "pad_maps", "GatherScorer",
           "score_rotations", "score_grid_gather", "score_poses"]


def bilinear_cells(gx: torch.Tensor, gy: torch.Tensor, h: int, w: int):
    """grid_sample coordinates → (flat index of the top-left corner in the zero-bordered (h+2)×(w+2) layout,
    fx, fy) of the bilinear footprint (align_corners=False). Points outside the image are clamped (the callers
    mask them)."""
    x = (((gx + 1.0) * w - 1.0) * 0.5).clamp(-1.0, w - 0.5)
    y = (((gy + 1.0) * h - 1.0) * 0.5).clamp(-1.0, h - 0.5)
    x0, y0 = torch.floor(x), torch.floor(y)
    base = (y0.to(torch.int64) + 1) * (w + 2) + (x0.to(torch.int64) + 1)
    return base, x - x0, y - y0


def bilinear_take(flat: torch.Tensor, base: torch.Tensor, fx: torch.Tensor, fy: torch.Tensor,
                   row_stride: int) -> torch.Tensor:
    """Bilinear samples from a flat zero-bordered array: corners base, base+1, base+W, base+W+1 (W = w+2)."""
    offsets = torch.tensor([0, 1, row_stride, row_stride + 1], dtype=torch.int64, device=base.device)
    index = base.unsqueeze(-1) + offsets
    v = flat.index_select(0, index.reshape(-1)).reshape(index.shape)     # index_select: ~4× faster than take
    v00, v01, v10, v11 = v.unbind(-1)
    top = v00 + fx * (v01 - v00)
    return top + fy * (v10 + fx * (v11 - v10) - top)


def similarity_maps(feature_map, features) -> torch.Tensor:
    """Per-vertex similarity maps S_k(p) = ⟨θ_k, F(p)⟩.

    Args:
        feature_map: (d, h, w) float, unit vectors over d (encoder output of one image).
        features: (K, d) float unit rows of the neural mesh.
    Returns:
        (K, h, w) float32 in [−1, 1], on the feature map's device.
    """
    F = torch.as_tensor(feature_map, dtype=torch.float32)
    theta = torch.as_tensor(features, dtype=torch.float32, device=F.device)
    return torch.einsum("kd,dhw->khw", theta, F)


def sample_maps(maps: torch.Tensor, grid_kn: torch.Tensor) -> torch.Tensor:
    """Bilinear samples of map k at its own points: maps (K, h, w), grid_kn (K, n, 2) → (K, n).

    Zero outside the map (padding 'zeros'), align_corners=False; differentiable in ``grid_kn``.
    """
    out = tnf.grid_sample(maps[:, None], grid_kn[:, :, None, :].to(maps.dtype), mode="bilinear",
                          padding_mode="zeros", align_corners=False)
    return out[:, 0, :, 0]


def sample_single_map(bg: torch.Tensor, grid_kn: torch.Tensor) -> torch.Tensor:
    """One map (h, w) sampled at all points grid_kn (K, n, 2) → (K, n)."""
    K, n, _ = grid_kn.shape
    out = tnf.grid_sample(bg[None, None], grid_kn.reshape(1, K * n, 1, 2).to(bg.dtype), mode="bilinear",
                          padding_mode="zeros", align_corners=False)
    return out.reshape(K, n)


def visible_mean_score(sim: torch.Tensor, visible: torch.Tensor, bg: torch.Tensor | None,
                        background_weight: float) -> torch.Tensor:
    """(K, n) samples, (K, n) visibility [, (K, n) background samples] → (n,) mean over visible vertices."""
    vis = visible.to(sim.dtype)
    values = sim if bg is None else sim - background_weight * bg
    return (values * vis).sum(0) / vis.sum(0).clamp_min(1.0)


def pad_maps(maps: torch.Tensor) -> torch.Tensor:
    """(K, h, w) maps → (K, (h+2)·(w+2)) with a zero border."""
    return tnf.pad(maps, (1, 1, 1, 1)).reshape(maps.shape[0], -1)


def score_rotations(flat: torch.Tensor, feature_hw: tuple[int, int], vertices: torch.Tensor, rotations: torch.Tensor,
                    camera, normals: torch.Tensor | None = None) -> torch.Tensor:
    """Score arbitrary poses by gather: mean over visible vertices of the bilinear similarity at the projection.

    Args:
        flat: (K·(h+2)·(w+2),) or (K, (h+2)·(w+2)) from :func:`padded_similarity`.
        feature_hw: (h, w). vertices: (K, 3) float32; rotations: (..., 3, 3) mesh → camera.
        camera: VirtualCamera-like or (S, focal_px, distance). normals: (K, 3) unit (default: the proxy's).
    Returns:
        (...) float32 scores — equal to :func:`score_poses` on a grid of the same rotations.
    """
    return GatherScorer(flat, feature_hw, torch.as_tensor(vertices), camera, normals)(torch.as_tensor(rotations))


def score_grid_gather(flat: torch.Tensor, h: int, w: int, grid: PoseGrid, index: torch.Tensor) -> torch.Tensor:
    """Scores of the grid poses ``index`` (n,) with all vertices from their stored projections, by gather."""
    K = grid.grid_kp.shape[0]
    g = grid.grid_kp.to(flat.device).index_select(1, index)                         # (K, n, 2)
    vis = grid.visible_kp.to(flat.device).index_select(1, index).to(flat.dtype)    # (K, n)
    base, fx, fy = bilinear_cells(g[..., 0], g[..., 1], h, w)
    base = base + (torch.arange(K, device=flat.device) * ((h + 2) * (w + 2)))[:, None]
    vals = bilinear_take(flat.reshape(-1), base, fx, fy, w + 2)
    return (vals * vis).sum(0) / vis.sum(0).clamp_min(1.0)


def score_poses(sim_maps: torch.Tensor, grid: PoseGrid, chunk_size: int = 4096,
                background_map: torch.Tensor | None = None, background_weight: float = 1.0,
                method: str = "gather") -> torch.Tensor:
    """Score every grid pose: mean over visible vertices of S_k at the vertex's projection.

    Args:
        sim_maps: (K, h, w) from :func:`similarity_maps`.
        grid: :class:`PoseGrid` built for the same vertices and camera.
        chunk_size: poses per call (memory ∝ K·chunk_size).
        background_map: optional (h, w) clutter score (:func:`clutter_similarity_map`); when given, each vertex
            contributes ``S_k(p) − background_weight·B(p)``: a vertex only counts by how much better it explains
            its pixel than the clutter model does (NeMo's foreground-vs-clutter comparison, per vertex).
        method: 'gather' (bilinear weights applied to an ``index_select`` of the four corners in a zero-bordered flat
            array) or 'grid_sample'; the two agree to float rounding.
    Returns:
        (P,) float32 scores (higher is better), on the maps' device.
    """
    if method not in ("gather", "grid_sample"):
        raise ValueError(f"method must be 'gather' or 'grid_sample', got {method!r}")
    maps = sim_maps.to(torch.float32)
    bg = None if background_map is None else torch.as_tensor(background_map, dtype=maps.dtype, device=maps.device)
    out = []
    with torch.no_grad():
        if method == "gather":
            h, w = maps.shape[1:]
            values = maps if bg is None else maps - background_weight * bg[None]
            flat = pad_maps(values)
            for start in range(0, grid.num_poses, chunk_size):
                index = torch.arange(start, min(start + chunk_size, grid.num_poses), device=maps.device)
                out.append(score_grid_gather(flat, h, w, grid, index))
            return torch.cat(out) if out else torch.zeros(0, device=maps.device)
        grid_kp = grid.grid_kp.to(maps.device)
        vis_kp = grid.visible_kp.to(maps.device)
        for start in range(0, grid.num_poses, chunk_size):
            g = grid_kp[:, start:start + chunk_size]
            sim = sample_maps(maps, g)
            bgs = None if bg is None else sample_single_map(bg, g)
            out.append(visible_mean_score(sim, vis_kp[:, start:start + chunk_size], bgs, background_weight))
    return torch.cat(out)

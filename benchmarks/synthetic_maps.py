"""Feature maps "seen" by a perfect encoder, for the tests and benchmarks of the pose search."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as tnf

from meshpose.inference.grid import camera_params, project_vertices

__all__ = ["synthetic_feature_map"]


def _cpu_float64(x) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().double()
    return torch.as_tensor(np.asarray(x), dtype=torch.float64)


def synthetic_feature_map(vertices, features, camera, rotation, feature_stride: int | None = None,
                          sigma_cells: float = 0.75, background_features=None, seed: int = 0) -> torch.Tensor:
    """A feature map "seen" by a perfect encoder: each visible vertex's feature splatted at its projection.

    F(c) = normalise(Σ_k vis_k · exp(−‖c − uv_k‖² / 2σ²) · θ_k) at every cell centre c (pixels), σ =
    ``sigma_cells``·stride; cells with no vertex weight > 1e-3 get a random unit background feature (or one of
    ``background_features`` (C, d)).

    Args:
        vertices: (K, 3); features: (K, d) unit rows; camera: VirtualCamera-like (its ``feature_stride`` is used
            unless given) or (S, focal_px, distance) with ``feature_stride``; rotation: (3, 3) mesh → camera.
    Returns:
        (d, h, w) float32 on the CPU, unit vectors over d, h = w = ⌈S / stride⌉.
    """
    size, focal, distance = camera_params(camera)
    stride = feature_stride or getattr(camera, "feature_stride", None) or 4
    V = _cpu_float64(vertices)
    theta = _cpu_float64(features)
    R = _cpu_float64(rotation)[None]
    g, vis = project_vertices(V, R, size, focal, distance)
    uv = (g[0] + 1.0) * size / 2.0                                                   # (K, 2) pixels
    h = -(-size // stride)
    centres = (torch.arange(h, dtype=torch.float64) + 0.5) * stride
    cy, cx = torch.meshgrid(centres, centres, indexing="ij")
    cells = torch.stack([cx, cy], -1).reshape(-1, 2)                                 # (h·w, 2) (u, v)
    sigma = sigma_cells * stride
    w = torch.exp(-((cells[:, None] - uv[None]) ** 2).sum(-1) / (2 * sigma**2)) * vis[0][None].double()
    Fm = w @ theta                                                                   # (h·w, d)
    empty = w.sum(-1) < 1e-3
    gen = torch.Generator().manual_seed(seed)
    if background_features is None:
        bgf = torch.randn(int(empty.sum()), theta.shape[1], generator=gen, dtype=torch.float64)
    else:
        B = _cpu_float64(background_features)
        bgf = B[torch.randint(0, B.shape[0], (int(empty.sum()),), generator=gen)]
    Fm[empty] = bgf
    Fm = tnf.normalize(Fm, dim=-1)
    return Fm.T.reshape(theta.shape[1], h, h).to(torch.float32).contiguous()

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

import math

import torch
import torch.nn.functional as tnf

from meshpose.inference.grid import PoseGrid, camera_params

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


# refinement: line-search steps (× δ) tried per iteration, and the step below which all vertices are used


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


def clutter_similarity_map(feature_map, clutter_features) -> torch.Tensor:
    """NeMo's clutter score: max over clutter (background) features c of ⟨c, F(p)⟩.

    feature_map: (d, h, w); clutter_features: (C, d) unit rows. Returns (h, w) float32.
    """
    F = torch.as_tensor(feature_map, dtype=torch.float32)
    C = torch.as_tensor(clutter_features, dtype=torch.float32, device=F.device)
    return torch.einsum("cd,dhw->chw", C, F).amax(0)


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


def padded_similarity(feature_map, features, clutter_features=None, background_weight: float = 1.0) -> torch.Tensor:
    """Similarity maps of :func:`similarity_maps` with a one-cell zero border, flat: (K, (h+2)·(w+2)) float32.

    The border makes a bilinear footprint that leaves the map read zeros (``grid_sample``'s zero padding) without
    any bounds test; row k, cell (i, j) of the map sits at ``k·(h+2)·(w+2) + (i+1)·(w+2) + (j+1)``. With
    ``clutter_features`` (C, d) every row is ``S_k − background_weight·B`` (see :func:`score_poses`).
    """
    F = torch.as_tensor(feature_map, dtype=torch.float32)
    d = F.shape[0]
    theta = torch.as_tensor(features, dtype=torch.float32, device=F.device)
    Fp = tnf.pad(F, (1, 1, 1, 1))
    S = theta @ Fp.reshape(d, -1)
    if clutter_features is not None:
        S = S - background_weight * clutter_similarity_map(Fp, clutter_features).reshape(1, -1)
    return S


def pad_maps(maps: torch.Tensor) -> torch.Tensor:
    """(K, h, w) maps → (K, (h+2)·(w+2)) with a zero border."""
    return tnf.pad(maps, (1, 1, 1, 1)).reshape(maps.shape[0], -1)


class GatherScorer:
    """Scores (and their gradients) of arbitrary rotations against one image's flat similarity array (all
    vertices, or the subset ``vertex_index``).

    Per rotation R (mesh → camera) and vertex k: P = R·V_k, camera point C = P + (0, 0, −D), cell coordinates
    x = s·P_x/z + w/2 − ½, y = −s·P_y/z + h/2 − ½ (z = −C_z, s = focal·w/S), visible iff front-facing and inside;
    the score is the mean over visible vertices of the bilinear sample (one ``index_select`` of the four corners
    in a zero-bordered flat array). The gradient is taken w.r.t. a camera-frame rotation vector ω of
    ``exp([ω]×)·R`` (so dP = ω × P), with the visibility held fixed, from the bilinear interpolant's derivatives:
    ∇_ω = mean_k P_k × ∂val_k/∂P_k.
    """

    def __init__(self, flat: torch.Tensor, feature_hw: tuple[int, int], vertices: torch.Tensor, camera,
                 normals: torch.Tensor | None = None, vertex_index: torch.Tensor | None = None):
        self.flat = flat.reshape(-1)
        self.h, self.w = int(feature_hw[0]), int(feature_hw[1])
        size, focal, self.distance = camera_params(camera)
        self.sx, self.sy = focal * self.w / size, focal * self.h / size
        V = vertices.to(device=self.flat.device, dtype=self.flat.dtype)
        N = tnf.normalize(V, dim=-1) if normals is None else normals.to(V)
        rows = torch.arange(V.shape[0], device=V.device)
        if vertex_index is not None:          # score with these vertices only (rows of ``flat`` stay vertex k's)
            rows = torch.as_tensor(vertex_index, dtype=torch.int64, device=V.device)
            V, N = V[rows], N[rows]
        self.K = V.shape[0]
        self.VN = torch.cat([V, N]).T.contiguous()                                 # (3, 2K)
        # front-facing ⇔ (R·n)·(R·V + t) < 0 ⇔ (R·n)_z > n·V / D, as (R·n)·(R·V) = n·V
        self.front_threshold = (N * V).sum(-1) / self.distance
        # a point at distance r from the centre projects within f·r/√(D² − r²) px of the principal point, so
        # when that stays inside the image for every vertex no inside test (or clamping) is needed
        r = float(torch.linalg.vector_norm(V, dim=-1).max()) if self.K else 0.0
        self.always_inside = r < self.distance and focal * r / math.sqrt(self.distance**2 - r**2) < size / 2 - 1e-3
        stride = (self.h + 2) * (self.w + 2)
        self.rows = rows * stride + (self.w + 3)
        dev, dt = V.device, V.dtype
        self.offsets = torch.tensor([0, 1, self.w + 2, self.w + 3], dtype=torch.int64, device=dev)
        self.scale = torch.tensor([self.sx, -self.sy], dtype=dt, device=dev).reshape(1, 2, 1)
        self.shift = torch.tensor([self.w / 2.0 - 0.5, self.h / 2.0 - 0.5], dtype=dt, device=dev).reshape(1, 2, 1)
        self.limit = torch.tensor([self.w - 0.5, self.h - 0.5], dtype=dt, device=dev).reshape(1, 2, 1)
        self.cell_stride = torch.tensor([1.0, self.w + 2.0], dtype=dt, device=dev).reshape(1, 2, 1)

    def __call__(self, rotations, grad: bool = False):
        """rotations (..., 3, 3) (torch or numpy) → scores (...) [, gradients (..., 3) w.r.t. the camera-frame
        rotation vector], torch float32 on the similarity array's device."""
        rotations = torch.as_tensor(rotations)
        lead = rotations.shape[:-2]
        R = rotations.to(device=self.flat.device, dtype=self.flat.dtype).reshape(-1, 3)
        n, K = R.shape[0] // 3, self.K
        P = (R @ self.VN).reshape(n, 3, 2 * K)
        Pxy, Pz = P[:, :2, :K], P[:, 2, :K]
        vis = P[:, 2, K:] > self.front_threshold
        iz = 1.0 / (self.distance - Pz if self.always_inside else (self.distance - Pz).clamp_min(1e-6))
        xy = Pxy * (iz.unsqueeze(1) * self.scale) + self.shift                    # (n, 2, K) cell coordinates
        if not self.always_inside:
            vis &= ((xy > -0.5) & (xy < self.limit)).all(1)
            xy = torch.maximum(torch.minimum(xy, self.limit), torch.full_like(xy, -1.0))
        corner = torch.floor(xy)
        f = xy - corner
        fx, fy = f[:, 0], f[:, 1]
        base = (corner * self.cell_stride).sum(1).to(torch.int64) + self.rows
        v = self.flat.index_select(0, (base.unsqueeze(-1) + self.offsets).reshape(-1)).reshape(n, K, 2, 2)
        dv = v[..., 1] - v[..., 0]                                                 # (n, K, 2) along x, rows y0, y1
        rows_x = v[..., 0] + fx.unsqueeze(-1) * dv                                 # x-interpolated rows
        top, dy = rows_x[..., 0], rows_x[..., 1] - rows_x[..., 0]
        weight = vis.to(top.dtype)
        weight = weight / weight.sum(-1, keepdim=True).clamp_min(1.0)
        scores = ((top + fy * dy) * weight).sum(-1).reshape(lead)
        if not grad:
            return scores
        dx = dv[..., 0] + fy * (dv[..., 1] - dv[..., 0])                            # ∂val/∂x
        a_xy = torch.stack([dx, dy], 1) * (weight * iz).unsqueeze(1) * self.scale  # ∂/∂P_x, ∂/∂P_y (weighted)
        a_z = (a_xy * Pxy).sum(1) * iz                                             # ∂/∂P_z
        A = torch.cat([a_xy, a_z.unsqueeze(1)], 1)
        g = torch.linalg.cross(P[:, :, :K], A, dim=1).sum(-1)                      # Σ_k P_k × ∂val_k/∂P_k
        return scores, g.reshape(*lead, 3)


def score_rotations(flat: torch.Tensor, feature_hw: tuple[int, int], vertices: torch.Tensor, rotations: torch.Tensor,
                    camera, normals: torch.Tensor | None = None) -> torch.Tensor:
    """Score arbitrary poses by gather: mean over visible vertices of the bilinear similarity at the projection.

    Args:
        flat: (K·(h+2)·(w+2),) or (K, (h+2)·(w+2)) from :func:`padded_similarity`.
        feature_hw: (h, w). vertices: (K, 3) float32; rotations: (..., 3, 3) mesh → camera.
        camera: VirtualCamera-like or (S, focal_px, distance). normals: (K, 3) unit (default: normalised vertices).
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

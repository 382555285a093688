"""Neural meshes: icosphere geometry with one feature vector per vertex, their visibility and momentum update.

A neural mesh (paper §3.2) = vertices (K, 3) float32 in its own mesh frame (an icosphere of radius r centred
at the origin, so its geometry does not depend on the instance's pose), faces (F, 3) int64 and features
θ (K, d) float32 with unit-norm rows. The Y instance meshes of a training run share vertices and faces, so
their features are one tensor (Y, K, d) held by :class:`NeuralMeshBank`.

Visibility (paper eq. for o_k): render the mesh depth map D for the view, sample it at each projected vertex
p_k and call the vertex visible iff ``|D(p_k) − d_k| ≤ τ_r`` and p_k lies inside the image. Both D and d_k are
depths along the optical axis (−z_cam, the rasteriser's depth), not Euclidean distances; for a vertex on the
visible surface the two agree up to the rasterisation error either way.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
import trimesh
from torch import nn

from meshpose.geometry.proxy import proxy_normals
from meshpose.model.camera import VirtualCamera

__all__ = [
    "make_icosphere",
    "vertex_neighbours",
    "twin_vertices",
    "NeuralMeshBank",
    "MeshVisibility",
    "get_rasterize",
    "compute_visibility",
    "vertex_visibility",
    "front_facing_visibility",
    "sphere_background_cells",
    "momentum_update",
    "sample_vertex_features",
]


def make_icosphere(subdivisions: int = 3, radius: float = 0.55,
                   height: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Geodesic polyhedron from ``trimesh.creation.icosphere``, optionally flattened along the up axis (z).

    Args:
        subdivisions: s; radius: object units; height: the z semi-axis over ``radius`` (1 = the sphere; below 1
            a spheroid closer to a low object such as a car, whose silhouette then bounds the object's height).
    Returns:
        vertices: (K, 3) float32, mesh frame, on the spheroid of horizontal radius ``radius`` and height
            ``height·radius`` (K = 10·4^s + 2: 642 for s = 3).
        faces: (F, 3) int64, outward (counter-clockwise seen from outside) winding, F = 20·4^s.
    """
    mesh = trimesh.creation.icosphere(subdivisions=int(subdivisions), radius=float(radius))
    vertices = np.asarray(mesh.vertices, dtype=np.float64) * np.array([1.0, 1.0, float(height)])
    return vertices.astype(np.float32), np.asarray(mesh.faces, dtype=np.int64)


def vertex_neighbours(vertices: torch.Tensor, radius: float) -> torch.Tensor:
    """3-D neighbourhoods N_k: (K, K) bool, True where ``0 < ‖V_k − V_l‖ < radius`` (the vertex itself excluded).

    Args:
        vertices: (K, 3) float, mesh frame; radius: object units.
    """
    dist = torch.cdist(vertices.float(), vertices.float())
    mask = dist < radius
    mask.fill_diagonal_(False)
    return mask


def twin_vertices(vertices: torch.Tensor) -> torch.Tensor:
    """(K,) int64: for each vertex V_k, the vertex nearest its front/back twin ``(−x, −y, z)`` — V_k turned 180°
    about the up axis (z). At a pose R and its twin R·F (F that half-turn) vertex k and ``twin[k]`` project to the
    same pixel, so a mesh whose θ_k and θ_twin[k] look alike cannot tell the object's front from its back. The
    icosphere (and the spheroid) is symmetric under that half-turn, so the map is exact: a permutation.

    Args:
        vertices: (K, 3) float, mesh frame (z up).
    """
    turned = vertices.float() * torch.tensor([-1.0, -1.0, 1.0], device=vertices.device)
    return torch.cdist(turned, vertices.float()).argmin(dim=1)


class NeuralMeshBank(nn.Module):
    """Y neural meshes that share one geometry.

    Buffers (saved in ``state_dict``, moved by ``.to(device)``):
        vertices: (K, 3) float32, mesh frame.
        faces: (F, 3) int64.
        features: (Y, K, d) float32, rows unit norm; initialised with seeded random unit vectors.

    Args:
        num_meshes: Y; vertices (K, 3); faces (F, 3) (numpy or torch); d: feature dimension;
        seed: seed of the random initial features; features: optional (Y, K, d) initial features
            (normalised on load).
    """

    def __init__(self, num_meshes: int, vertices, faces, d: int = 128, seed: int = 0,
                 features: torch.Tensor | None = None):
        super().__init__()
        vertices = torch.as_tensor(np.asarray(vertices, dtype=np.float32))
        faces = torch.as_tensor(np.asarray(faces, dtype=np.int64))
        if vertices.dim() != 2 or vertices.shape[1] != 3 or faces.dim() != 2 or faces.shape[1] != 3:
            raise ValueError(f"vertices must be (K, 3) and faces (F, 3), got {tuple(vertices.shape)}, "
                             f"{tuple(faces.shape)}")
        if features is None:
            gen = torch.Generator().manual_seed(int(seed))
            features = torch.randn(int(num_meshes), vertices.shape[0], int(d), generator=gen)
        features = torch.as_tensor(features, dtype=torch.float32)
        if features.shape != (int(num_meshes), vertices.shape[0], int(d)):
            raise ValueError(f"features must be ({num_meshes}, {vertices.shape[0]}, {d}), "
                             f"got {tuple(features.shape)}")
        self.register_buffer("vertices", vertices)
        self.register_buffer("faces", faces)
        self.register_buffer("features", F.normalize(features, dim=-1))

    @property
    def num_meshes(self) -> int:
        return self.features.shape[0]

    @property
    def num_vertices(self) -> int:
        return self.features.shape[1]

    @property
    def dim(self) -> int:
        return self.features.shape[2]

    def extra_repr(self) -> str:
        return f"num_meshes={self.num_meshes}, num_vertices={self.num_vertices}, d={self.dim}"


# ---------------------------------------------------------------------------------------------- visibility
@dataclass
class MeshVisibility:
    """Visibility of the vertices of B views.

    Attributes:
        visible: (B, K) bool, o_k.
        silhouette: (B, H, W) bool, the rendered mesh mask at the render resolution (H = W = render size).
        depth_map: (B, H, W) float32, rendered depth (−z_cam, object units), +inf on background.
    """

    visible: torch.Tensor
    silhouette: torch.Tensor
    depth_map: torch.Tensor


def get_rasterize() -> Callable:
    """The depth renderer: ``meshpose.render.rasterize`` (CONTRACTS.md), also found in ``meshpose.render.rasterizer``.

    Raises ImportError naming the missing module when neither exists.
    """
    try:
        from meshpose.render import rasterize  # type: ignore[attr-defined]
        return rasterize
    except ImportError:
        pass
    try:
        from meshpose.render.rasterizer import rasterize
        return rasterize
    except ImportError as exc:
        raise ImportError("vertex visibility needs meshpose.render.rasterize (the depth renderer); "
                          "pass rasterize_fn=... or use front_facing_visibility for the convex icosphere") from exc


def _sample_depth_footprint(depth_map: torch.Tensor, uv: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
    """|D(p_k) − d_k| using the 2×2 pixel footprint of bilinear sampling at p_k.

    The closest of the four depths is compared, so a visible vertex on the silhouette is not lost to a
    neighbouring pixel centre that falls just off the mesh. depth_map (B, H, W); uv (B, K, 2) in render
    pixels; depth (B, K). Returns (B, K) float, +inf where all four pixels are background.
    """
    batch, height, width = depth_map.shape
    x = uv[..., 0] - 0.5
    y = uv[..., 1] - 0.5
    x0 = torch.floor(x).long()
    y0 = torch.floor(y).long()
    flat = depth_map.reshape(batch, -1)
    best = torch.full_like(depth, float("inf"))
    for dx in (0, 1):
        for dy in (0, 1):
            xi = (x0 + dx).clamp(0, width - 1)
            yi = (y0 + dy).clamp(0, height - 1)
            sampled = torch.gather(flat, 1, yi * width + xi)
            best = torch.minimum(best, (sampled - depth).abs())
    return best


def compute_visibility(
    vertices: torch.Tensor,
    faces: torch.Tensor,
    R: torch.Tensor,
    camera: VirtualCamera,
    tau: float = 0.05,
    render_size: int | None = None,
    rasterize_fn: Callable | None = None,
) -> MeshVisibility:
    """The paper's depth test for B views of one mesh geometry.

    Args:
        vertices: (K, 3) float32, mesh frame; faces: (F, 3) int64.
        R: (B, 3, 3) float, mesh frame → camera.
        camera: the :class:`VirtualCamera` (t = (0, 0, −distance)).
        tau: τ_r in object units (depth along the optical axis). The default 0.05 (≈ 0.09 of the sphere radius)
            separates front and back vertices of the 642-vertex icosphere at ≥ 64 px renders; at feature
            resolution (≤ 32 px) use ≈ 0.1.
        render_size: side of the rendered depth map in pixels, default ``camera.image_size``
            (``camera.feature_size`` renders at the feature resolution, cheaper and coarser).
        rasterize_fn: a ``rasterize(verts_cam, faces, image_size, focal, principal) -> Fragments`` (CONTRACTS.md);
            default :func:`get_rasterize`.
    Returns:
        :class:`MeshVisibility`; computed without gradients.
    """
    rasterize = rasterize_fn or get_rasterize()
    size = int(render_size or camera.image_size)
    scale = size / camera.image_size
    with torch.no_grad():
        R = R.float()
        vertices = vertices.to(R.device, torch.float32)
        verts_cam = camera.to_camera_frame(vertices, R)
        fragments = rasterize(verts_cam, faces.to(R.device), (size, size), camera.focal_px * scale,
                              (size / 2.0, size / 2.0))
        uv, depth = camera.project(vertices, R)
        diff = _sample_depth_footprint(fragments.depth, uv * scale, depth)
        visible = (diff <= tau) & camera.inside_image(uv)
    return MeshVisibility(visible=visible, silhouette=fragments.mask, depth_map=fragments.depth)


def vertex_visibility(vertices, faces, R, camera: VirtualCamera, tau: float = 0.05, render_size: int | None = None,
                      rasterize_fn: Callable | None = None) -> torch.Tensor:
    """o_k for B views: (B, K) bool. See :func:`compute_visibility` for the arguments."""
    return compute_visibility(vertices, faces, R, camera, tau, render_size, rasterize_fn).visible


def front_facing_visibility(vertices: torch.Tensor, R: torch.Tensor, camera: VirtualCamera,
                            normals: torch.Tensor | None = None) -> torch.Tensor:
    """Analytic visibility of the vertices of an origin-centred sphere or spheroid: (B, K) bool.

    A vertex V_k (outward normal n_k, ``meshpose.geometry.proxy``) is visible iff it faces the camera,
    ``n_k · (C − V_k) > 0`` with C the camera centre in the mesh frame, and it projects inside the image. For the
    convex proxy this equals the depth test away from the silhouette (a fast path that needs no renderer).
    ``normals`` (K, 3): the proxy's, when the caller has them (the trainer fits them once, not every step).
    """
    with torch.no_grad():
        R = R.float()
        vertices = vertices.to(R.device, torch.float32)
        normals = proxy_normals(vertices) if normals is None else normals.to(R.device, torch.float32)
        centre = camera.camera_center(R)  # (B, 3)
        facing = (normals[None] * (centre[:, None, :] - vertices[None])).sum(-1) > 0
        uv, _ = camera.project(vertices, R)
        return facing & camera.inside_image(uv)


def sphere_background_cells(camera: VirtualCamera, radius: float, device=None) -> torch.Tensor:
    """(h, w) bool feature cells that lie wholly outside the disk silhouette of an origin-centred sphere.

    The sphere's silhouette contains that of the inscribed icosphere, so these cells are background for every
    pose (the analytic twin of max-pooling the rendered mask to the feature grid).
    """
    size, stride = camera.feature_size, camera.feature_stride
    rad = camera.sphere_silhouette_radius_px(radius)
    edges = torch.arange(size + 1, dtype=torch.float32, device=device) * stride - camera.image_size / 2.0
    lo, hi = edges[:-1], edges[1:]
    # Distance from the image centre to the nearest point of each cell (per axis, 0 when the cell spans it).
    near = torch.where((lo <= 0) & (hi >= 0), torch.zeros_like(lo), torch.minimum(lo.abs(), hi.abs()))
    return (near[:, None] ** 2 + near[None, :] ** 2) > rad**2


# ---------------------------------------------------------------------------------------------- features
def sample_vertex_features(feature_map: torch.Tensor, uv: torch.Tensor, camera: VirtualCamera,
                           normalize: bool = True) -> torch.Tensor:
    """f_k = F(p_k): bilinear ``grid_sample`` of the feature map at the projected vertices.

    Args:
        feature_map: (B, d, h, w) float, covering the S×S image (h = S / stride).
        uv: (B, K, 2) image pixels (column, row).
        camera: gives S for the pixel → grid normalisation (align_corners=False).
        normalize: re-normalise the interpolated features to unit norm (bilinear mixing shortens them).
    Returns:
        (B, K, d) float; zero vectors for vertices outside the image. Differentiable in ``feature_map``.
    """
    grid = camera.uv_to_grid(uv.to(feature_map.dtype))[:, None]  # (B, 1, K, 2)
    sampled = F.grid_sample(feature_map, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    sampled = sampled[:, :, 0].transpose(1, 2)  # (B, K, d)
    return F.normalize(sampled, dim=-1, eps=1e-6) if normalize else sampled


@torch.no_grad()
def momentum_update(bank: NeuralMeshBank | torch.Tensor, mesh_ids: torch.Tensor, features: torch.Tensor,
                    visible: torch.Tensor, beta: float = 0.9) -> None:
    """In-place momentum update of the vertex features (paper, after CoKe).

    ``θ_k ← normalise(o_k (1 − β) f_k + (1 − o_k + β o_k) θ_k)``: a visible vertex moves towards the observed
    feature, an invisible one is left exactly unchanged.

    Several views of the same mesh in one batch: their visible features are averaged per vertex first
    (f̄_k = Σ_b o_bk f_bk / Σ_b o_bk) and the update is applied once with f̄_k, so the result does not
    depend on the order of the views in the batch (with one view it is the formula above).

    Args:
        bank: a :class:`NeuralMeshBank` or its (Y, K, d) features tensor, modified in place.
        mesh_ids: (B,) int64 in [0, Y), the mesh of each view.
        features: (B, K, d) float, observed f_k (detached; unit norm expected).
        visible: (B, K) bool or {0, 1} float, o_k; or o_k times a weight ≥ 0 of the view (train.far_view_weight):
            the features are averaged with these weights, and a weight sum w below 1 shrinks the step, θ_k ←
            normalise(w (1 − β) f̄_k + β θ_k), so one view of weight w moves the mesh about w of a view's step.
        beta: momentum β.
    """
    theta = bank.features if isinstance(bank, NeuralMeshBank) else bank
    mesh_ids = mesh_ids.to(theta.device).long()
    features = features.detach().to(theta.dtype)
    weight = visible.to(theta.dtype)
    meshes, inverse = torch.unique(mesh_ids, return_inverse=True)
    # One-hot (U, B) membership: a dense product is deterministic on every device (unlike index_add_).
    member = (inverse[None, :] == torch.arange(len(meshes), device=theta.device)[:, None]).to(theta.dtype)
    count = member @ weight  # (U, K)
    total = (member @ (weight[..., None] * features).flatten(1)).view(len(meshes), *features.shape[1:])
    mean = total / count.clamp(min=1.0)[..., None]
    old = theta[meshes]
    new = F.normalize((1.0 - beta) * mean + beta * old, dim=-1)
    theta[meshes] = torch.where(count[..., None] > 0, new, old)

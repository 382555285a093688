"""NeMo-style render-and-compare pose estimation, kept as the reference to measure the fast path against.

What NeMo does (NeMo ``solve_pose``): render the neural mesh's features with a rasteriser at the
feature-map resolution, F_syn(p) = barycentric interpolation of the vertex features of the face seen at pixel p,
compare with the image's feature map F, and
    * pick the best of 144 initial poses (12 azimuths × 4 elevations × 3 thetas) by the reconstruction loss,
    * optimise (a, e, θ) of the best one by 300 Adam steps (lr 0.05, betas (0.4, 0.6), the learning rate × 0.2
      after each third of the steps), re-rendering at every step.
Loss (NeMo ``loss_fg_only`` / ``loss_fg_bg``): with obj(p) = ⟨F_syn(p), F(p)⟩ on the rendered foreground
(rows of F_syn re-normalised) and 0 elsewhere,
    * no clutter features:  L = 1 − mean_{p ∈ fg} obj(p);
    * clutter features c:   L = 1 − (mean_p max(obj(p), B(p)) − mean_p B(p)), B(p) = max_c ⟨c, F(p)⟩, over all pixels
      (background pixels count through B: explaining a pixel is only worth what it beats the clutter by).

Gradients. Our rasteriser (meshpose.render) returns barycentrics without gradients w.r.t. the vertices, so
the rendered map is not differentiable in the pose. We use the exact *image-side* equivalent instead of a soft
rasteriser: at the current pose each foreground pixel q sees a surface point X_q = Σ b_i V_i (the rasterised
barycentrics) carrying the feature θ(X_q) = F_syn(q). The loss is rewritten as a function of the pose P through
where those surface points land, ``obj_q(P) = ⟨θ(X_q), F(π_P(X_q))⟩`` with F sampled bicubically. At the
current pose π_P(X_q) = q is a cell centre, where bicubic sampling returns F(q) exactly, so the value equals the
rasterised loss. (Bicubic, not bilinear: every sample sits exactly on a cell centre, where the bilinear
derivative is one-sided — a forward difference that biased the optimum by ≈ 3° in our tests; the bicubic
kernel is C¹ there, i.e. a central difference.) Its gradient is the first-order change of the loss when
the rendered surface moves over the image (brightness constancy: moving the mesh by δ changes ⟨F_syn, F⟩ at q
as ⟨θ(X_q), F(q + δ)⟩ does, up to the change of which surface point a pixel sees). Visibility and the
foreground mask are re-rasterised every step and held fixed within it, as a hard rasteriser's gradient does.
Why it is a faithful stand-in for NeMo's PyTorch3D gradient: same loss value, same initialisation, same
optimiser and schedule, same per-step re-rendering; only the first-order term is taken on the image side
instead of the mesh side. Both vanish where the rendering matches the image (checked: at the true pose of a
synthetic map the image-side gradient is ≈ 0 and the optimum lies within 0.1° of it). The silhouette of the
(convex, origin-centred) icosphere barely changes with rotation, so the background term has (almost) no pose
gradient to miss.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as tnf

from meshpose.geometry.pose import canonical_pascal_angles, pascal_pose_to_rotmat
from meshpose.geometry.torch_pose import pascal_pose_to_rotmat_t, project_centred_t
from meshpose.inference.gather import camera_params
from meshpose.inference.scoring import clutter_similarity_map
from meshpose.inference.search import PoseHypothesis
from meshpose.render import interpolate, rasterize

__all__ = [
    "NEMO_AZIMUTHS",
    "NEMO_ELEVATIONS",
    "NEMO_THETAS",
    "nemo_initial_poses",
    "render_feature_maps",
    "reconstruction_loss",
    "estimate_pose_reference",
]

NEMO_AZIMUTHS = np.linspace(0.0, 2 * np.pi, 12, endpoint=False)
NEMO_ELEVATIONS = np.linspace(-np.pi / 6, np.pi / 3, 4)
NEMO_THETAS = np.linspace(-np.pi / 6, np.pi / 6, 3)


def nemo_initial_poses() -> np.ndarray:
    """NeMo's 144 initial poses, (144, 3) float64 radians [a, e, θ], azimuth-major."""
    a, e, t = np.meshgrid(NEMO_AZIMUTHS, NEMO_ELEVATIONS, NEMO_THETAS, indexing="ij")
    return np.stack([a.ravel(), e.ravel(), t.ravel()], -1)


def _feature_camera(camera, feature_hw: tuple[int, int]) -> tuple[float, tuple[float, float], float, int]:
    """Camera scaled to feature-map pixels: (focal, principal (w/2, h/2), distance, image_size S)."""
    size, focal, distance = camera_params(camera)
    h, w = feature_hw
    return focal * w / size, (w / 2.0, h / 2.0), distance, size


def _to_camera(vertices: torch.Tensor, R: torch.Tensor, distance: float) -> torch.Tensor:
    cam = torch.einsum("bij,kj->bki", R, vertices.to(R.dtype))
    return cam + torch.tensor([0.0, 0.0, -distance], dtype=cam.dtype, device=cam.device)


def render_feature_maps(vertices, faces, features, rotations, camera, feature_hw: tuple[int, int]):
    """Rasterise the neural mesh's features at the feature-map resolution.

    Args:
        vertices: (K, 3) float32 mesh frame; faces: (F, 3) int64; features: (K, d) unit rows.
        rotations: (B, 3, 3) mesh frame → camera. camera: VirtualCamera-like or (S, focal_px, distance).
        feature_hw: (h, w) of the feature map; the camera is scaled by w/S so feature cells are pixels.
    Returns:
        (F_syn (B, h, w, d) float32, rows re-normalised on the foreground, zeros elsewhere;
         fragments (meshpose.render.Fragments) of the rasterisation).
    """
    V = torch.as_tensor(vertices, dtype=torch.float32)
    theta = torch.as_tensor(features, dtype=torch.float32, device=V.device)
    R = torch.as_tensor(rotations, dtype=torch.float32, device=V.device)
    focal, principal, distance, _ = _feature_camera(camera, feature_hw)
    with torch.no_grad():
        fragments = rasterize(_to_camera(V, R, distance), faces, feature_hw, focal, principal)
        F_syn = interpolate(fragments, faces, theta[None])
        F_syn = tnf.normalize(F_syn, dim=-1) * fragments.mask[..., None]
    return F_syn, fragments


def reconstruction_loss(F_syn: torch.Tensor, mask: torch.Tensor, feature_map: torch.Tensor,
                        clutter_map: torch.Tensor | None = None) -> torch.Tensor:
    """NeMo's feature reconstruction loss per rendered image (module docstring).

    Args:
        F_syn: (B, h, w, d) rendered features; mask: (B, h, w) bool foreground; feature_map: (d, h, w);
        clutter_map: optional (h, w) clutter score B(p).
    Returns:
        (B,) float32 loss (lower is better).
    """
    obj = torch.einsum("bhwd,dhw->bhw", F_syn, feature_map.to(F_syn.dtype)) * mask
    if clutter_map is None:
        return 1.0 - obj.sum((1, 2)) / mask.sum((1, 2)).clamp_min(1)
    clu = clutter_map.to(obj.dtype)[None].expand_as(obj)
    return 1.0 - (torch.maximum(obj, clu).mean((1, 2)) - clu.mean((1, 2)))


def _surface_samples(vertices, faces, features, R: torch.Tensor, camera, feature_hw):
    """Rasterise one pose; return the foreground's surface points (N, 3) mesh frame, their unit features (N, d),
    the mask (h, w) and the number of pixels."""
    F_syn, fragments = render_feature_maps(vertices, faces, features, R[None], camera, feature_hw)
    mask = fragments.mask[0]
    with torch.no_grad():
        points = interpolate(fragments, faces, vertices.to(torch.float32)[None])[0]
    return points[mask], F_syn[0][mask], mask


def _image_side_loss(angles, points, theta_q, mask, feature_map, clutter_map, camera, feature_hw):
    """Loss of the current rendering as a function of the pose, through where its surface points project."""
    R = pascal_pose_to_rotmat_t(angles[0], angles[1], angles[2])
    size, focal, distance = camera_params(camera)
    uv, _ = project_centred_t(points, R, focal, distance, size)
    grid = (2.0 * uv / size - 1.0)[None, :, None, :]                                         # (1, N, 1, 2)
    sampled = tnf.grid_sample(feature_map[None], grid, mode="bicubic", padding_mode="zeros",
                              align_corners=False)[0, :, :, 0].T                                 # (N, d)
    obj = (sampled * theta_q).sum(-1)
    if clutter_map is None:
        return 1.0 - obj.mean()
    clu_q = tnf.grid_sample(clutter_map[None, None], grid, mode="bicubic", padding_mode="zeros",
                            align_corners=False)[0, 0, :, 0]
    h, w = feature_hw
    background = clutter_map[~mask]
    total = torch.maximum(obj, clu_q).sum() + background.clamp_min(0.0).sum()
    return 1.0 - (total / (h * w) - clutter_map.mean())


def estimate_pose_reference(feature_map, vertices, faces, features, camera, steps: int = 300, lr: float = 0.05,
                            betas=(0.4, 0.6), lr_decay: float = 0.2, init_poses=None, clutter_features=None,
                            init_batch: int = 144) -> list[PoseHypothesis]:
    """NeMo-style pose estimation: best of the initial poses by rasterised loss, then Adam on (a, e, θ).

    Args:
        feature_map: (d, h, w) unit feature map. vertices: (K, 3); faces: (F, 3) int64; features: (K, d).
        camera: VirtualCamera-like or (S, focal_px, distance); the feature map covers the S×S image.
        steps, lr, betas, lr_decay: Adam iterations, step size (radians), betas, lr × ``lr_decay`` after each third.
        init_poses: (N, 3) radians; default :func:`nemo_initial_poses` (144).
        clutter_features: optional (C, d) background features → NeMo's loss_fg_bg.
        init_batch: initial poses rasterised per batch.
    Returns:
        [PoseHypothesis] — one, the optimised pose; ``score`` = 1 − final loss (higher is better).
    """
    Fm = torch.as_tensor(feature_map, dtype=torch.float32)
    feature_hw = (int(Fm.shape[1]), int(Fm.shape[2]))
    device = Fm.device
    V = torch.as_tensor(np.asarray(vertices) if not isinstance(vertices, torch.Tensor) else vertices,
                        dtype=torch.float32).to(device)
    faces = torch.as_tensor(np.asarray(faces) if not isinstance(faces, torch.Tensor) else faces,
                            dtype=torch.int64).to(device)
    theta = torch.as_tensor(features, dtype=torch.float32).to(device)
    clutter = None if clutter_features is None else clutter_similarity_map(Fm, clutter_features)
    init = nemo_initial_poses() if init_poses is None else np.asarray(init_poses, np.float64).reshape(-1, 3)

    losses = []
    for start in range(0, len(init), init_batch):
        chunk = init[start:start + init_batch]
        R = torch.as_tensor(pascal_pose_to_rotmat(chunk[:, 0], chunk[:, 1], chunk[:, 2]), dtype=torch.float32,
                            device=device)
        F_syn, fragments = render_feature_maps(V, faces, theta, R, camera, feature_hw)
        losses.append(reconstruction_loss(F_syn, fragments.mask, Fm, clutter))
    losses = torch.cat(losses)
    best = int(torch.argmin(losses))

    angles = torch.tensor(init[best], dtype=torch.float32, device=device, requires_grad=True)
    opt = torch.optim.Adam([angles], lr=lr, betas=tuple(betas))
    decay_every = max(steps // 3, 1)
    for step in range(steps):
        with torch.no_grad():
            R = pascal_pose_to_rotmat_t(angles[0], angles[1], angles[2])
        points, theta_q, mask = _surface_samples(V, faces, theta, R, camera, feature_hw)
        opt.zero_grad()
        loss = _image_side_loss(angles, points, theta_q, mask, Fm, clutter, camera, feature_hw)
        loss.backward()
        opt.step()
        if (step + 1) % decay_every == 0:
            for group in opt.param_groups:
                group["lr"] *= lr_decay
    with torch.no_grad():
        R = pascal_pose_to_rotmat_t(angles[0], angles[1], angles[2])
        F_syn, fragments = render_feature_maps(V, faces, theta, R[None], camera, feature_hw)
        loss_value = float(reconstruction_loss(F_syn, fragments.mask, Fm, clutter)[0])
    a = canonical_pascal_angles(angles.detach().double().cpu().numpy())
    rotation = pascal_pose_to_rotmat(a[0], a[1], a[2])
    return [PoseHypothesis(rotation, float(a[0]), float(a[1]), float(a[2]), 1.0 - loss_value)]


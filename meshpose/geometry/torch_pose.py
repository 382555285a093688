"""Differentiable torch twins of meshpose.geometry.pose (same conventions, docs/ARCHITECTURE.md "Conventions").

Used where poses are optimised (render-and-compare refinement) or many poses are projected at once.
Tested against the numpy versions in float32 and float64. :func:`project_centred_t` is the one projection of
the virtual camera (object on the optical axis, principal point at the image centre) that the pose search,
the NeMo-style reference, the orbit calibration and the visual hull all use.
"""

from __future__ import annotations

import math

import torch

__all__ = ["rot_x_t", "rot_z_t", "pascal_pose_to_rotmat_t", "project_points_t", "project_centred_t",
           "rotmat_geodesic_t"]


def rot_z_t(phi: torch.Tensor) -> torch.Tensor:
    """(...) radians → (..., 3, 3) rotation about +z."""
    c, s = torch.cos(phi), torch.sin(phi)
    o, z = torch.ones_like(phi), torch.zeros_like(phi)
    return torch.stack([torch.stack([c, -s, z], -1), torch.stack([s, c, z], -1), torch.stack([z, z, o], -1)], -2)


def rot_x_t(phi: torch.Tensor) -> torch.Tensor:
    """(...) radians → (..., 3, 3) rotation about +x."""
    c, s = torch.cos(phi), torch.sin(phi)
    o, z = torch.ones_like(phi), torch.zeros_like(phi)
    return torch.stack([torch.stack([o, z, z], -1), torch.stack([z, c, -s], -1), torch.stack([z, s, c], -1)], -2)


def pascal_pose_to_rotmat_t(azimuth: torch.Tensor, elevation: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
    """``Rz(θ)·Rx(e − π/2)·Rz(−a)``; radians, broadcastable (...) → (..., 3, 3)."""
    azimuth, elevation, theta = torch.broadcast_tensors(azimuth, elevation, theta)
    return rot_z_t(theta) @ rot_x_t(elevation - math.pi / 2) @ rot_z_t(-azimuth)


def project_points_t(points: torch.Tensor, R: torch.Tensor, t: torch.Tensor, focal, principal):
    """Pinhole projection, PASCAL3D+ image convention (u = column, v = row, y flipped).

    Args:
        points: (..., N, 3) object-frame points; R: (..., 3, 3); t: (..., 3) with x_cam = R·X + t.
        focal: pixels, float or (...) tensor; principal: (2,) or (..., 2) pixels.
    Returns:
        uv (..., N, 2) pixels; depth (..., N) = −z_cam.
    """
    cam = torch.einsum("...ij,...nj->...ni", R, points) + t[..., None, :]
    depth = -cam[..., 2]
    focal = torch.as_tensor(focal, dtype=points.dtype, device=points.device)
    principal = torch.as_tensor(principal, dtype=points.dtype, device=points.device)
    f = focal[..., None] if focal.ndim else focal
    u = f * cam[..., 0] / depth + principal[..., None, 0]
    v = -f * cam[..., 1] / depth + principal[..., None, 1]
    return torch.stack([u, v], -1), depth


def project_centred_t(points: torch.Tensor, R: torch.Tensor, focal_px: float, distance: float,
                      image_size: float) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`project_points_t` for the virtual camera: ``x_cam = R·X + (0, 0, −distance)``, principal point
    (S/2, S/2).

    Args:
        points: (N, 3) or (..., N, 3) object-frame points (object units); R: (..., 3, 3) object → camera.
        focal_px: pixels; distance: object units; image_size: S, pixels.
    Returns:
        uv (..., N, 2) pixels (u column, v row); depth (..., N) = −z_cam, object units.
    """
    t = torch.zeros(R.shape[:-2] + (3,), dtype=R.dtype, device=R.device)
    t[..., 2] = -distance
    principal = torch.full((2,), image_size / 2.0, dtype=R.dtype, device=R.device)
    return project_points_t(points.to(R.dtype), R, t, focal_px, principal)


def rotmat_geodesic_t(R1: torch.Tensor, R2: torch.Tensor) -> torch.Tensor:
    """Geodesic angle (radians) between (..., 3, 3) rotations."""
    rel = R1.transpose(-1, -2) @ R2
    cos = (rel.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0) / 2.0
    return torch.arccos(cos.clamp(-1.0, 1.0))

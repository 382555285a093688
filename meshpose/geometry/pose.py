"""PASCAL3D+ pose conventions (docs/ARCHITECTURE.md "Conventions"), in numpy.

Object frame: z up, length along y, front towards -y, unit scale.
A pose is (azimuth a, elevation e, theta θ, distance d), radians here.
World→camera rotation (NeMo ``cal_rotation_matrix``): ``R = Rz(θ) · Rx(e − π/2) · Rz(−a)``.
Camera centre ``C = d·(cos e·sin a, −cos e·cos a, sin e)``; the camera looks along −z of its frame,
so ``R @ C = (0, 0, d)`` and the translation is ``t = −R·C = (0, 0, −d)``.
Image coordinates follow PASCAL3D+ ``project_3d.m``: ``u = f·x/(−z) + px`` (column),
``v = −f·y/(−z) + py`` (row, y flipped).

Every function broadcasts over leading dimensions and keeps the input float dtype
(float32 stays float32, anything else becomes float64).
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "rot_x",
    "rot_z",
    "pascal_pose_to_rotmat",
    "rotmat_to_pascal_pose",
    "rotmat_to_elevation",
    "canonical_pascal_angles",
    "pascal_pose_to_camera_center",
    "pascal_pose_to_extrinsics",
    "project_points",
    "look_at_rotmat",
    "geodesic_distance",
    "wrap_angle",
]


def _float(x) -> np.ndarray:
    a = np.asarray(x)
    return a if a.dtype == np.float32 else a.astype(np.float64)


def rot_z(phi) -> np.ndarray:
    """Rotation about +z by ``phi`` (radians, shape (...)) → (..., 3, 3): [[c,−s,0],[s,c,0],[0,0,1]]."""
    phi = _float(phi)
    c, s = np.cos(phi), np.sin(phi)
    o, z = np.ones_like(phi), np.zeros_like(phi)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


def rot_x(phi) -> np.ndarray:
    """Rotation about +x by ``phi`` (radians, shape (...)) → (..., 3, 3): [[1,0,0],[0,c,−s],[0,s,c]]."""
    phi = _float(phi)
    c, s = np.cos(phi), np.sin(phi)
    o, z = np.ones_like(phi), np.zeros_like(phi)
    return np.stack([np.stack([o, z, z], -1), np.stack([z, c, -s], -1), np.stack([z, s, c], -1)], -2)


def pascal_pose_to_rotmat(azimuth, elevation, theta) -> np.ndarray:
    """World(object)→camera rotation for a PASCAL3D+ pose.

    Args:
        azimuth, elevation, theta: radians, broadcastable shapes (...).
    Returns:
        R: (..., 3, 3), ``Rz(θ) · Rx(e − π/2) · Rz(−a)``.
    """
    a, e, t = np.broadcast_arrays(_float(azimuth), _float(elevation), _float(theta))
    return rot_z(t) @ rot_x(e - np.pi / 2) @ rot_z(-a)


def rotmat_to_pascal_pose(R) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inverse of :func:`pascal_pose_to_rotmat`.

    Args:
        R: (..., 3, 3) world→camera rotation.
    Returns:
        (azimuth in [0, 2π), elevation in [−π/2, π/2], theta in (−π, π]), radians, each (...).
        At the poles (|e| = π/2) azimuth and theta are coupled; azimuth is set to 0 there.
    """
    R = _float(R)
    # The third row of R is the unit camera centre C/d; the third column is Rz(θ)·(0, cos e, sin e).
    e = rotmat_to_elevation(R)
    cos_e = np.sqrt(R[..., 2, 0] ** 2 + R[..., 2, 1] ** 2)
    pole = cos_e < 1e-6
    a = np.where(pole, 0.0, np.arctan2(R[..., 2, 0], -R[..., 2, 1]))
    t = np.where(pole, np.arctan2(R[..., 1, 0], R[..., 0, 0]), np.arctan2(-R[..., 0, 2], R[..., 1, 2]))
    a = np.mod(a, 2 * np.pi)
    a = np.where(a >= 2 * np.pi, a - 2 * np.pi, a)  # np.mod rounds tiny negatives up to exactly 2π
    t = np.where(t <= -np.pi, t + 2 * np.pi, t)  # arctan2(−0, −1) = −π: keep the range half-open (−π, π]
    return a.astype(R.dtype), e.astype(R.dtype), t.astype(R.dtype)


def rotmat_to_elevation(R) -> np.ndarray:
    """(..., 3, 3) world→camera rotations → (...,) the camera's PASCAL3D+ elevation above the world's xy plane,
    radians in [−π/2, π/2] (float32 for float32 input, else float64): the camera centre is ``d · R[2, :]``, so
    e = arcsin(R₃₃). The elevation of :func:`rotmat_to_pascal_pose`, without its azimuth and theta."""
    return np.arcsin(np.clip(_float(R)[..., 2, 2], -1.0, 1.0))


def canonical_pascal_angles(angles) -> np.ndarray:
    """(..., 3) radians [a, e, θ] → the same rotations' canonical angles (a ∈ [0, 2π), e ∈ [−π/2, π/2],
    θ ∈ (−π, π]), (..., 3) float64."""
    angles = np.asarray(angles, np.float64)
    R = pascal_pose_to_rotmat(angles[..., 0], angles[..., 1], angles[..., 2])
    return np.stack(rotmat_to_pascal_pose(R), -1)


def pascal_pose_to_camera_center(azimuth, elevation, distance) -> np.ndarray:
    """Camera centre in the object frame, ``d·(cos e·sin a, −cos e·cos a, sin e)`` → (..., 3)."""
    a, e, d = np.broadcast_arrays(_float(azimuth), _float(elevation), _float(distance))
    return np.stack([d * np.cos(e) * np.sin(a), -d * np.cos(e) * np.cos(a), d * np.sin(e)], -1)


def pascal_pose_to_extrinsics(azimuth, elevation, theta, distance) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) with ``x_cam = R·X + t``; R (..., 3, 3), t (..., 3) = (0, 0, −d)."""
    R = pascal_pose_to_rotmat(azimuth, elevation, theta)
    C = pascal_pose_to_camera_center(azimuth, elevation, distance)
    t = -np.einsum("...ij,...j->...i", R, C)
    return R, t


def project_points(points, R, t, focal, principal) -> tuple[np.ndarray, np.ndarray]:
    """Pinhole projection in the PASCAL3D+ image convention.

    Args:
        points: (..., N, 3) object-frame points.
        R: (..., 3, 3) world→camera rotation; t: (..., 3) translation (x_cam = R·X + t).
        focal: focal length in pixels (scalar or (...)); principal: (px, py) in pixels, (2,) or (..., 2).
    Returns:
        uv: (..., N, 2) pixel coordinates (column, row); depth: (..., N) distance along the viewing axis (−z_cam).
    """
    points, R, t = _float(points), _float(R), _float(t)
    cam = np.einsum("...ij,...nj->...ni", R, points) + t[..., None, :]
    depth = -cam[..., 2]
    focal = _float(focal)[..., None]
    principal = _float(principal)
    u = focal * cam[..., 0] / depth + principal[..., None, 0]
    v = -focal * cam[..., 1] / depth + principal[..., None, 1]
    return np.stack([u, v], -1), depth


def look_at_rotmat(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """World→camera rotation of a camera at ``eye`` looking at ``target`` (camera looks along its −z,
    its +y is the projection of ``up``). eye, target: (..., 3) → (..., 3, 3) with rows (x̂, ŷ, ẑ) of the camera."""
    eye, target, up = np.broadcast_arrays(_float(eye), _float(target), _float(up))
    z = eye - target
    z = z / np.linalg.norm(z, axis=-1, keepdims=True)
    x = np.cross(up, z)
    x = x / np.linalg.norm(x, axis=-1, keepdims=True)
    y = np.cross(z, x)
    return np.stack([x, y, z], -2)


def geodesic_distance(R1, R2) -> np.ndarray:
    """Rotation error ``‖logm(R1ᵀ·R2)‖_F / √2`` in radians, (..., 3, 3) × (..., 3, 3) → (...)."""
    R1, R2 = _float(R1), _float(R2)
    rel = np.swapaxes(R1, -1, -2) @ R2
    cos = (np.trace(rel, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.arccos(np.clip(cos, -1.0, 1.0))


def wrap_angle(x) -> np.ndarray:
    """Wrap radians to (−π, π]."""
    x = _float(x)
    w = np.pi - np.mod(np.pi - x, 2 * np.pi)
    return np.where(w <= -np.pi, w + 2 * np.pi, w)

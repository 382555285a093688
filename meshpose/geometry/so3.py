"""Rotation sets: uniform random rotations, a near-uniform deterministic SO(3) grid, PASCAL pose grids; the turn
about the up axis nearest a rotation."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from meshpose.geometry.pose import pascal_pose_to_rotmat

__all__ = ["random_rotations", "super_fibonacci_rotations", "pascal_pose_grid", "rotations_near",
           "nearest_turn_about_up"]


def random_rotations(n: int, seed: int = 0) -> np.ndarray:
    """n rotations drawn uniformly (Haar) from SO(3) → (n, 3, 3) float64."""
    return Rotation.random(n, random_state=seed).as_matrix()


def super_fibonacci_rotations(n: int) -> np.ndarray:
    """Deterministic near-uniform SO(3) grid (Alexa, "Super-Fibonacci Spirals", CVPR 2022) → (n, 3, 3)."""
    phi, psi = np.sqrt(2.0), 1.533751168755204288118041
    s = np.arange(n) + 0.5
    r, big_r = np.sqrt(s / n), np.sqrt(1.0 - s / n)
    alpha, beta = 2 * np.pi * s / phi, 2 * np.pi * s / psi
    quat_xyzw = np.stack([r * np.sin(alpha), r * np.cos(alpha), big_r * np.sin(beta), big_r * np.cos(beta)], -1)
    return Rotation.from_quat(quat_xyzw).as_matrix()


def pascal_pose_grid(azimuth_deg, elevation_deg, theta_deg) -> tuple[np.ndarray, np.ndarray]:
    """Cartesian grid of PASCAL poses.

    Args: 1-D sequences of degrees. Returns (angles (N, 3) radians [a, e, θ], rotations (N, 3, 3)),
    azimuth-major order.
    """
    a, e, t = np.meshgrid(np.radians(azimuth_deg), np.radians(elevation_deg), np.radians(theta_deg), indexing="ij")
    angles = np.stack([a.ravel(), e.ravel(), t.ravel()], -1)
    return angles, pascal_pose_to_rotmat(angles[:, 0], angles[:, 1], angles[:, 2])


def rotations_near(center, n: int, max_angle: float, seed: int = 0) -> np.ndarray:
    """n rotations within ``max_angle`` radians of ``center`` (3, 3), uniform axis, uniform angle → (n, 3, 3)."""
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    angle = rng.uniform(0, max_angle, size=(n, 1))
    return np.asarray(center) @ Rotation.from_rotvec(axis * angle).as_matrix()


def nearest_turn_about_up(R) -> np.ndarray:
    """The rotation about z (the frames' up axis) nearest ``R`` in the Frobenius norm: ``Rz(ψ)`` with
    ψ = atan2(R₁₀ − R₀₁, R₀₀ + R₁₁), the maximiser of tr(Rz(ψ)ᵀ·R). R: (..., 3, 3) → (..., 3, 3) float64."""
    R = np.asarray(R, np.float64)
    psi = np.arctan2(R[..., 1, 0] - R[..., 0, 1], R[..., 0, 0] + R[..., 1, 1])
    c, s = np.cos(psi), np.sin(psi)
    out = np.zeros(R.shape)
    out[..., 0, 0], out[..., 0, 1], out[..., 1, 0], out[..., 1, 1], out[..., 2, 2] = c, -s, s, c, 1.0
    return out

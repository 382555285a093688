"""Degree-based rotation helpers shared by the pose-search, reference and merge tests."""

import numpy as np

from meshpose.geometry.pose import geodesic_distance, pascal_pose_to_rotmat


def deg(R1, R2) -> float:
    """Geodesic angle between two rotations, degrees."""
    return float(np.degrees(geodesic_distance(R1, R2)))


def rot(a, e, t) -> np.ndarray:
    """PASCAL3D+ (azimuth, elevation, theta) in degrees → 3×3 rotation."""
    return pascal_pose_to_rotmat(np.radians(a), np.radians(e), np.radians(t))

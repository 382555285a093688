"""The virtual camera shared by train, merge and evaluate (the paper's "unified camera distance").

Every training view, merge and test image is interpreted through one pinhole camera: the object (its
icosphere) sits at the origin of its own frame, the camera at distance ``distance`` looks at it along the
optical axis, so ``x_cam = R·X + t`` with ``t = (0, 0, −distance)`` for every rotation R (mesh frame → camera,
docs/ARCHITECTURE.md "Conventions"). Projection follows :func:`meshpose.geometry.torch_pose.project_points_t`
(u = column, v = row, y flipped, pixel (i, j) centred at (j + 0.5, i + 0.5), principal point (S/2, S/2)).

Default scale: ``focal_px`` is chosen so that the default icosphere (radius 0.55, which covers a unit-extent
object) spans ``DEFAULT_SPHERE_FRACTION = 0.8`` of the image width — the crops of the pipeline fit the object's
box long side to 200/256 ≈ 0.78 of the image. With this focal a unit-length object seen broadside spans
≈ 0.72 of the image (the sphere is 10 % larger than the object it covers).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:   # torch is imported where a method needs it: the exported estimator reads cameras without torch
    import torch

__all__ = ["DEFAULT_DISTANCE", "DEFAULT_SPHERE_RADIUS", "DEFAULT_SPHERE_FRACTION", "default_focal_px",
           "default_feature_stride", "VirtualCamera"]

DEFAULT_DISTANCE = 5.0
DEFAULT_SPHERE_RADIUS = 0.55
DEFAULT_SPHERE_FRACTION = 0.8


def default_focal_px(image_size: int, distance: float = DEFAULT_DISTANCE, sphere_radius: float = DEFAULT_SPHERE_RADIUS,
                     fraction: float = DEFAULT_SPHERE_FRACTION) -> float:
    """Focal length (pixels) at which a sphere of ``sphere_radius`` at ``distance`` spans ``fraction`` of the image.

    The silhouette of a sphere of radius r at distance D is a disk of radius ``f·r/√(D² − r²)`` pixels.
    """
    if not 0 < sphere_radius < distance:
        raise ValueError(f"need 0 < sphere_radius < distance, got {sphere_radius}, {distance}")
    return fraction * image_size / 2.0 * math.sqrt(distance**2 - sphere_radius**2) / sphere_radius


def default_feature_stride(image_size: int) -> int:
    """NeMo's choice: stride 4 for images ≤ 128 px, else 8."""
    return 4 if image_size <= 128 else 8


@dataclass(frozen=True)
class VirtualCamera:
    """Pinhole camera looking at the origin from ``distance`` (object-frame units).

    Attributes:
        image_size: S, square image side in pixels.
        focal_px: focal length in pixels; ``None`` → :func:`default_focal_px` (sphere of radius 0.55 spans 80 %).
        distance: camera-to-origin distance in object units (unit-extent objects), default 5.
        feature_stride: pixels per feature-map cell; ``None`` → 4 for S ≤ 128, else 8.
    """

    image_size: int = 128
    focal_px: float | None = None
    distance: float = DEFAULT_DISTANCE
    feature_stride: int | None = None

    def __post_init__(self):
        object.__setattr__(self, "image_size", int(self.image_size))
        if self.focal_px is None:
            object.__setattr__(self, "focal_px", default_focal_px(self.image_size, self.distance))
        object.__setattr__(self, "focal_px", float(self.focal_px))
        if self.feature_stride is None:
            object.__setattr__(self, "feature_stride", default_feature_stride(self.image_size))
        object.__setattr__(self, "feature_stride", int(self.feature_stride))
        if self.image_size <= 0 or self.focal_px <= 0 or self.distance <= 0 or self.feature_stride <= 0:
            raise ValueError(f"invalid camera {self}")

    # ----------------------------------------------------------------- intrinsics / extrinsics
    @property
    def principal(self) -> tuple[float, float]:
        """Principal point (cx, cy) = (S/2, S/2) in pixels."""
        return (self.image_size / 2.0, self.image_size / 2.0)

    @property
    def feature_size(self) -> int:
        """Side of the feature map, ⌈S / stride⌉ cells."""
        return -(-self.image_size // self.feature_stride)

    def to_dict(self) -> dict:
        """Plain dict (JSON-able) of the four fields; ``VirtualCamera(**d)`` rebuilds it."""
        return asdict(self)

    def extrinsics(self, R: torch.Tensor) -> torch.Tensor:
        """Translation t (B, 3) = (0, 0, −distance) for rotations R (B, 3, 3), in R's dtype/device."""
        t = R.new_zeros(R.shape[:-2] + (3,))
        t[..., 2] = -self.distance
        return t

    def camera_center(self, R: torch.Tensor) -> torch.Tensor:
        """Camera centre in the mesh frame, C = −Rᵀ·t = distance·R[2, :], (B, 3)."""
        return self.distance * R[..., 2, :]

    def to_camera_frame(self, vertices: torch.Tensor, R: torch.Tensor) -> torch.Tensor:
        """Mesh-frame vertices (K, 3) → camera-frame (B, K, 3) for rotations R (B, 3, 3)."""
        import torch

        return torch.einsum("bij,kj->bki", R, vertices.to(R.dtype)) + self.extrinsics(R)[:, None, :]

    def project(self, vertices: torch.Tensor, R: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Project mesh-frame vertices for a batch of rotations.

        Args:
            vertices: (K, 3) float, mesh frame (object units).
            R: (B, 3, 3) float, mesh frame → camera.
        Returns:
            uv: (B, K, 2) image pixels (column, row); depth: (B, K) = −z_cam in object units.
        """
        from meshpose.geometry.torch_pose import project_points_t

        points = vertices.to(R.dtype).expand(R.shape[0], *vertices.shape)
        principal = R.new_tensor(self.principal)
        return project_points_t(points, R, self.extrinsics(R), self.focal_px, principal)

    # ----------------------------------------------------------------- pixel ↔ feature-map coordinates
    def uv_to_grid(self, uv: torch.Tensor) -> torch.Tensor:
        """Image pixels (..., 2) → ``grid_sample`` coordinates ``2·uv/S − 1`` (align_corners=False).

        The feature map covers the image exactly (cell j spans pixels [j·stride, (j+1)·stride)), so the same
        normalisation addresses the image and the feature map.
        """
        return 2.0 * uv / self.image_size - 1.0

    def uv_to_cell(self, uv: torch.Tensor) -> torch.Tensor:
        """Image pixels (..., 2) → integer feature cell (column, row) (..., 2) int64 (floor(uv / stride))."""
        return uv.div(self.feature_stride, rounding_mode="floor").long()

    def inside_image(self, uv: torch.Tensor) -> torch.Tensor:
        """(..., 2) pixels → (...) bool, True where 0 ≤ u < S and 0 ≤ v < S."""
        return ((uv >= 0) & (uv < self.image_size)).all(dim=-1)

    def sphere_silhouette_radius_px(self, radius: float) -> float:
        """Pixel radius of the (disk) silhouette of an origin-centred sphere of ``radius``."""
        return self.focal_px * radius / math.sqrt(self.distance**2 - radius**2)

"""Synthetic "real" photographs: one shape at a PASCAL3D+ pose, on white or on clutter.

The image is unannotated as far as the pipeline is concerned; the caller keeps the pose it passed in its
hidden ground-truth table. The principal point is jittered by a few % of the image size and the light
direction is jittered per image, so the images are not perfectly centred, uniformly lit renders.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np

from meshpose.geometry.pose import pascal_pose_to_extrinsics
from meshpose.render import render_mesh
from meshpose.synth.shapes import Shape

__all__ = ["SceneCamera", "render_scene", "sample_principal", "clutter_background", "jittered_light_dir",
           "DEFAULT_LIGHT_DIR_CAM"]

DEFAULT_LIGHT_DIR_CAM = (0.3, 0.5, 1.0)


@dataclass(frozen=True)
class SceneCamera:
    """Camera of the synthetic photos.

    Attributes:
        image_size: S, the image is S×S pixels.
        focal_px: focal length in pixels. With the defaults a unit-extent object spans about 160 of 256 px.
        distance: camera-to-object-centre distance, object units (the object's longest extent is 1).
        principal_jitter: the principal point is the image centre (S/2, S/2) plus a uniform offset in
            [−principal_jitter·S, +principal_jitter·S] per axis.
    """

    image_size: int = 256
    focal_px: float = 480.0
    distance: float = 3.0
    principal_jitter: float = 0.03

    def __post_init__(self):
        if self.image_size < 1 or self.focal_px <= 0 or self.distance <= 0.5 or not 0 <= self.principal_jitter < 0.5:
            raise ValueError(f"invalid SceneCamera {self}")


def render_scene(
    shape: Shape,
    azimuth: float,
    elevation: float,
    theta: float,
    camera: SceneCamera,
    background: Literal["white", "clutter"],
    rng: np.random.Generator,
    light_jitter: float = 0.3,
    principal=None,
) -> tuple[np.ndarray, np.ndarray]:
    """Render ``shape`` at the PASCAL3D+ pose (azimuth, elevation, theta; radians, object frame).

    Args:
        shape: the instance (object frame, unit extent).
        azimuth, elevation, theta: radians; the camera sits at ``camera.distance``.
        camera: intrinsics and distance; the principal point is jittered from ``rng``.
        background: 'white' (255) or 'clutter' (random shapes and noise from ``rng``).
        rng: the only source of randomness (principal offset, light direction, clutter).
        light_jitter: each component of the camera-frame light direction (0.3, 0.5, 1.0) is perturbed by
            a uniform offset in [−light_jitter, light_jitter] before normalising.
        principal: (u, v) pixels; ``None`` draws it with :func:`sample_principal` (pass it to record it).
    Returns:
        image: (S, S, 3) uint8 RGB; mask: (S, S) bool, True on object pixels.
    """
    size = camera.image_size
    principal = sample_principal(camera, rng) if principal is None else np.asarray(principal, float)
    light = jittered_light_dir(rng, light_jitter)
    R, t = pascal_pose_to_extrinsics(azimuth, elevation, theta, camera.distance)
    out = render_mesh(shape.vertices, shape.faces, R[None], t[None], camera.focal_px, principal, size,
                      face_colors=shape.face_colors, light_dir_cam=light, background=1.0)
    rgb = np.round(out.rgb[0].numpy() * 255).clip(0, 255).astype(np.uint8)
    mask = out.mask[0].numpy().astype(bool)
    if background == "white":
        return rgb, mask
    if background == "clutter":
        return np.where(mask[..., None], rgb, clutter_background(size, rng)), mask
    raise ValueError(f"background must be 'white' or 'clutter', got {background!r}")


def sample_principal(camera: SceneCamera, rng: np.random.Generator) -> np.ndarray:
    """Principal point (2,) float64 pixels: the image centre plus the camera's uniform jitter. The object's
    origin projects there (it sits on the optical axis)."""
    jitter = rng.uniform(-camera.principal_jitter, camera.principal_jitter, 2) * camera.image_size
    return camera.image_size / 2 + jitter


def jittered_light_dir(rng: np.random.Generator, jitter: float) -> np.ndarray:
    """Unit light direction (3,) float64 in the camera frame near DEFAULT_LIGHT_DIR_CAM (towards the camera)."""
    light = np.asarray(DEFAULT_LIGHT_DIR_CAM) + rng.uniform(-jitter, jitter, 3)
    return light / np.linalg.norm(light)


def clutter_background(size: int, rng: np.random.Generator, num_blobs: int = 24,
                       noise_std: float = 10.0) -> np.ndarray:
    """A random textured background (S, S, 3) uint8: a random base colour, ``num_blobs`` filled rectangles and
    ellipses of random colours and sizes, a slight blur, then Gaussian pixel noise of ``noise_std`` grey levels."""
    image = np.empty((size, size, 3), np.uint8)
    image[:] = rng.integers(40, 220, 3)
    for _ in range(num_blobs):
        color = tuple(int(c) for c in rng.integers(0, 256, 3))
        center = tuple(int(c) for c in rng.integers(0, size, 2))
        half = tuple(int(c) for c in rng.integers(max(2, size // 32), max(3, size // 4), 2))
        if rng.random() < 0.5:
            p0 = (center[0] - half[0], center[1] - half[1])
            p1 = (center[0] + half[0], center[1] + half[1])
            cv2.rectangle(image, p0, p1, color, thickness=-1)
        else:
            cv2.ellipse(image, center, half, float(rng.uniform(0, 180)), 0, 360, color, thickness=-1)
    image = cv2.GaussianBlur(image, (0, 0), sigmaX=max(0.5, size / 256))
    noisy = image.astype(np.float32) + rng.normal(0.0, noise_std, image.shape).astype(np.float32)
    return np.clip(np.round(noisy), 0, 255).astype(np.uint8)

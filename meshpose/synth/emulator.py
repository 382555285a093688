"""Zero-1-to-3 emulator: novel views of a known 3D shape with the real model's kinds of error.

Pose: Zero-1-to-3 orbits the camera about the object's *up* axis from the input camera, so a view requested
at (Δaz, Δel) really is at ``(a₀ + Δaz, e₀ + Δel, θ₀)`` in the object frame (``geometry.views.orbit_pose``),
which differs from the paper's nominal LookAt pose ``P_y·ΔP_m`` whenever the input camera is tilted
(e₀ ≠ 0 or θ₀ ≠ 0). The emulator renders the true orbit, then adds:

* pose noise: ``ε_az ~ N(0, σ_az)``, ``ε_el ~ N(0, σ_el)`` on every view except Δ = (0, 0), which re-renders
  the input pose exactly (the model is conditioned on that very image);
* Janus flips: with probability ``janus_p``, a view with ``|Δaz| ≥ janus_min_abs_daz_deg`` (Δaz wrapped to
  (−180°, 180°]; never the input view Δ = (0, 0)) is rendered from azimuth + 180° (the model confused front
  and back);
* appearance defects on every view (view 0 included: it is still a generated image): a per-channel gain
  ``1 + color_shift·N(0, 1)`` and a smooth additive texture field of amplitude ``texture_noise`` on the object
  pixels, then a Gaussian blur of ``blur_sigma_px`` over the whole image.

``true_poses`` records the pose actually rendered (noise and flip included); elevation is clipped to
±89° (Zero-1-to-3's polar angle cannot pass the pole). Backgrounds are white, the object is centred
(principal point = image centre), θ stays θ₀. With :meth:`EmulatorNoise.exact` the images are exact renders
of the true orbit.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import cv2
import numpy as np

from meshpose.geometry.pose import pascal_pose_to_extrinsics
from meshpose.render import render_mesh
from meshpose.synth.shapes import Shape

__all__ = ["EmulatorNoise", "EmulatedViews", "emulate_views", "sample_view_poses", "render_views",
           "apply_appearance_defects", "MAX_ABS_ELEVATION"]

MAX_ABS_ELEVATION = np.deg2rad(89.0)
RENDER_BATCH = 16  # views rasterised per render_mesh call (bounds memory at 256 px)
TEXTURE_GRID = 8  # the texture-noise field is drawn on a TEXTURE_GRID² grid and upsampled smoothly


@dataclass(frozen=True)
class EmulatorNoise:
    """The emulator's error knobs; all zeros gives exact views (the upper bound's setting).

    Attributes:
        sigma_azimuth_deg, sigma_elevation_deg: std of the Gaussian pose noise (degrees).
        janus_p: probability of a front/back flip for eligible views.
        janus_min_abs_daz_deg: a view is eligible when |Δaz| ≥ this (degrees).
        blur_sigma_px: Gaussian blur std in pixels (0: none).
        color_shift: std of the per-view, per-channel multiplicative gain on the object (0: none).
        texture_noise: amplitude (in [0, 1] intensity) of the smooth additive texture field on the object.
    """

    sigma_azimuth_deg: float = 10.0
    sigma_elevation_deg: float = 5.0
    janus_p: float = 0.05
    janus_min_abs_daz_deg: float = 90.0
    blur_sigma_px: float = 0.6
    color_shift: float = 0.05
    texture_noise: float = 0.03

    def __post_init__(self):
        for f in fields(self):
            if getattr(self, f.name) < 0:
                raise ValueError(f"EmulatorNoise.{f.name} must be ≥ 0, got {getattr(self, f.name)}")
        if self.janus_p > 1:
            raise ValueError(f"EmulatorNoise.janus_p must be ≤ 1, got {self.janus_p}")

    @classmethod
    def exact(cls) -> EmulatorNoise:
        """No pose noise, no Janus flips, no appearance defects."""
        return cls(**{f.name: 0.0 for f in fields(cls)})


@dataclass(frozen=True, eq=False)
class EmulatedViews:
    """M emulated views of one instance.

    Attributes:
        images: (M, S, S, 3) uint8 RGB on white.
        true_poses: (M, 3) float64 radians [azimuth in [0, 2π), elevation, theta] in the object frame: the
            pose each image was actually rendered at (orbit + noise + flip).
        janus: (M,) bool, True where the view was flipped front/back.
    """

    images: np.ndarray
    true_poses: np.ndarray
    janus: np.ndarray


def sample_view_poses(input_pose, deltas_deg, noise: EmulatorNoise,
                      rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """The poses the emulator renders for the requested offsets.

    Args:
        input_pose: (a₀, e₀, θ₀) radians, object frame, of the input image's camera.
        deltas_deg: (M, 2) degrees [Δaz, Δel], Zero-1-to-3's relative offsets.
        noise: the knobs (only the pose ones are used).
        rng: draws exactly 3·M numbers (ε_az, ε_el, Janus uniforms), whatever the knobs.
    Returns:
        true_poses (M, 3) float64 radians [a ∈ [0, 2π), e ∈ [−89°, 89°], θ = θ₀]; janus (M,) bool.
    """
    a0, e0, t0 = (float(x) for x in input_pose)
    deltas = np.asarray(deltas_deg, dtype=np.float64).reshape(-1, 2)
    num = len(deltas)
    eps_az, eps_el, janus_u = rng.standard_normal(num), rng.standard_normal(num), rng.random(num)
    is_input_view = np.all(deltas == 0, axis=1)
    eps_az = np.where(is_input_view, 0.0, eps_az * noise.sigma_azimuth_deg)
    eps_el = np.where(is_input_view, 0.0, eps_el * noise.sigma_elevation_deg)
    wrapped_daz = 180.0 - np.mod(180.0 - deltas[:, 0], 360.0)  # (−180, 180]
    eligible = (np.abs(wrapped_daz) >= noise.janus_min_abs_daz_deg) & ~is_input_view
    janus = eligible & (janus_u < noise.janus_p)
    azimuth = a0 + np.deg2rad(deltas[:, 0] + eps_az + np.where(janus, 180.0, 0.0))
    elevation = np.clip(e0 + np.deg2rad(deltas[:, 1] + eps_el), -MAX_ABS_ELEVATION, MAX_ABS_ELEVATION)
    poses = np.stack([np.mod(azimuth, 2 * np.pi), elevation, np.full(num, t0)], -1)
    return poses, janus


def emulate_views(shape: Shape, input_pose, deltas_deg, image_size: int, focal_px: float, distance: float,
                  noise: EmulatorNoise, rng: np.random.Generator) -> EmulatedViews:
    """Emulated Zero-1-to-3 views of ``shape`` from an input camera at ``input_pose``.

    Args:
        shape: the instance (object frame, unit extent).
        input_pose: (a₀, e₀, θ₀) radians, object frame.
        deltas_deg: (M, 2) degrees [Δaz, Δel].
        image_size: S, output views are S×S; focal_px: focal length in pixels; distance: camera distance in
            object units (Zero-1-to-3 keeps the input's distance).
        noise: the error knobs; ``EmulatorNoise.exact()`` for exact renders of the true orbit.
        rng: the only source of randomness (poses first, then appearance view by view).
    Returns:
        :class:`EmulatedViews` with images (M, S, S, 3) uint8, true_poses (M, 3) radians, janus (M,) bool.
    """
    poses, janus = sample_view_poses(input_pose, deltas_deg, noise, rng)
    rgb, mask = render_views(shape, poses, image_size, focal_px, distance)
    images = np.stack([apply_appearance_defects(rgb[i], mask[i], noise, rng) for i in range(len(poses))]) \
        if len(poses) else np.zeros((0, image_size, image_size, 3), np.uint8)
    return EmulatedViews(images=images, true_poses=poses, janus=janus)


def render_views(shape: Shape, poses: np.ndarray, image_size: int, focal_px: float,
                 distance: float) -> tuple[np.ndarray, np.ndarray]:
    """Centred renders on white at ``poses`` (M, 3) radians → rgb (M, S, S, 3) float32 [0, 1], mask (M, S, S) bool."""
    rgb, mask = [], []
    for start in range(0, len(poses), RENDER_BATCH):
        a, e, t = poses[start:start + RENDER_BATCH].T
        R, tr = pascal_pose_to_extrinsics(a, e, t, distance)
        out = render_mesh(shape.vertices, shape.faces, R, tr, focal_px, (image_size / 2, image_size / 2),
                          image_size, face_colors=shape.face_colors, background=1.0)
        rgb.append(out.rgb.numpy())
        mask.append(out.mask.numpy())
    if not rgb:
        return np.zeros((0, image_size, image_size, 3), np.float32), np.zeros((0, image_size, image_size), bool)
    return np.concatenate(rgb), np.concatenate(mask)


def apply_appearance_defects(rgb: np.ndarray, mask: np.ndarray, noise: EmulatorNoise,
                             rng: np.random.Generator) -> np.ndarray:
    """Colour gain and texture field on the object, then blur; rgb (S, S, 3) float [0, 1], mask (S, S) bool
    → (S, S, 3) uint8. Draws 3 + 3·TEXTURE_GRID² numbers from ``rng`` whatever the knobs."""
    size = rgb.shape[0]
    gain = 1.0 + noise.color_shift * rng.standard_normal(3)
    field = rng.standard_normal((TEXTURE_GRID, TEXTURE_GRID, 3)).astype(np.float32)
    out = rgb.astype(np.float32)
    if noise.color_shift > 0 or noise.texture_noise > 0:
        texture = cv2.resize(field, (size, size), interpolation=cv2.INTER_CUBIC) * noise.texture_noise
        defected = np.clip(out * gain.astype(np.float32) + texture, 0.0, 1.0)
        out = np.where(mask[..., None], defected, out)
    if noise.blur_sigma_px > 0:
        out = cv2.GaussianBlur(out, (0, 0), sigmaX=noise.blur_sigma_px, borderType=cv2.BORDER_REPLICATE)
    return np.round(out * 255).clip(0, 255).astype(np.uint8)

"""Zero-1-to-3 emulator: novel views of a known 3-D shape with the real model's kinds of error.

Pose: Zero-1-to-3 orbits the camera about the object's *up* axis from the input camera, so a view requested at
(Δaz, Δel) is at ``(a₀ + Δaz, e₀ + Δel, θ₀)`` in the object frame (``geometry.views.orbit_pose``), which differs
from the paper's nominal LookAt pose whenever the input camera is tilted. The emulator renders that orbit with the
model's failure modes, each a knob of :class:`EmulatorNoise` (0 turns it off; :meth:`EmulatorNoise.exact` turns
off all of them). Defaults are estimates of the real model's behaviour unless a source is named:

* **orbit tilt** (``orbit_tilt_sigma_deg``): the model has to guess the input's elevation, and its views orbit
  the up axis it believes in, tilted by one error ε ~ N(0, σ) per instance (One-2-3-45 added an elevation
  estimator because of this; Zero123++ moved to absolute elevations). The input view itself stays exact.
* **pose noise** (``sigma_azimuth_deg``, ``sigma_elevation_deg``): Zero-1-to-3's pose control is crude; every
  view but the input gets ε_az, ε_el.
* **front/back flips** (``janus_p``): views with |Δaz| ≥ ``janus_min_abs_daz_deg`` are rendered from azimuth
  + 180° with this probability (its users report 180° flips on cars often).
* **hallucinated unseen side** (``hallucination_p``): a view with |Δaz| ≥ ``hallucination_min_abs_daz_deg``
  shows a side the input never saw; with this probability it is drawn from the prior — another instance's shape
  and paint (``prior``) or the object's own front mirrored onto its back, half and half.
* **scale and centre drift** (``scale_drift``, ``centre_drift``): per view, a zoom exp(N(0, σ)) and a shift
  N(0, σ·S) of the object (its generated images drift in size and position).
* **appearance drift** (``color_shift``, ``texture_noise``, ``blur_sigma_px``, grown by ``drift_growth`` with
  |Δaz|/180°, and ``detail_loss``: far views lose detail by a down- and up-sampling of factor
  1 + detail_loss·|Δaz|/180°). The views keep the emulator's own flat shading (meshpose.render.render_mesh),
  unlike the photos (meshpose.synth.photo).

``true_rotations`` records what each image was actually rendered at (tilt, noise and flips included); elevation is
clipped to ±89° in the model's believed frame (its polar angle cannot pass the pole).
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import cv2
import numpy as np

from meshpose.geometry.pose import pascal_pose_to_rotmat, rotmat_to_pascal_pose
from meshpose.render import render_mesh
from meshpose.synth.shapes import Shape

__all__ = ["EmulatorNoise", "EmulatedViews", "emulate_views", "sample_view_rotations", "render_views",
           "apply_appearance_defects", "mirrored_front", "MAX_ABS_ELEVATION"]

MAX_ABS_ELEVATION = np.deg2rad(89.0)
RENDER_BATCH = 16  # views rasterised per render_mesh call (bounds memory at 256 px)
TEXTURE_GRID = 8  # the texture-noise field is drawn on a TEXTURE_GRID² grid and upsampled smoothly


@dataclass(frozen=True)
class EmulatorNoise:
    """The emulator's error knobs (module docstring); all zeros gives exact views (the upper bound's setting)."""

    sigma_azimuth_deg: float = 10.0
    sigma_elevation_deg: float = 5.0
    janus_p: float = 0.05
    janus_min_abs_daz_deg: float = 90.0
    blur_sigma_px: float = 0.6
    color_shift: float = 0.05
    texture_noise: float = 0.03
    orbit_tilt_sigma_deg: float = 0.0
    scale_drift: float = 0.0
    centre_drift: float = 0.0
    hallucination_p: float = 0.0
    hallucination_min_abs_daz_deg: float = 120.0
    drift_growth: float = 0.0
    detail_loss: float = 0.0

    def __post_init__(self):
        for f in fields(self):
            if getattr(self, f.name) < 0:
                raise ValueError(f"EmulatorNoise.{f.name} must be ≥ 0, got {getattr(self, f.name)}")
        for name in ("janus_p", "hallucination_p"):
            if getattr(self, name) > 1:
                raise ValueError(f"EmulatorNoise.{name} must be ≤ 1, got {getattr(self, name)}")

    @classmethod
    def exact(cls) -> EmulatorNoise:
        """No tilt, pose noise, flips, hallucination, drift or appearance defects."""
        return cls(**{f.name: 0.0 for f in fields(cls)})


@dataclass(frozen=True, eq=False)
class EmulatedViews:
    """M emulated views of one instance.

    Attributes:
        images: (M, S, S, 3) uint8 RGB on white.
        true_rotations: (M, 3, 3) float64 object frame → camera: what each image was rendered at.
        janus: (M,) bool, True where the view was flipped front/back.
        hallucinated: (M,) bool, True where the unseen side was drawn from the prior.
        orbit_tilt_deg: the instance's tilt of the orbit (degrees).
    """

    images: np.ndarray
    true_rotations: np.ndarray
    janus: np.ndarray
    hallucinated: np.ndarray
    orbit_tilt_deg: float

    @property
    def true_poses(self) -> np.ndarray:
        """(M, 3) float64 radians [a ∈ [0, 2π), e, θ] of ``true_rotations``."""
        return np.stack(rotmat_to_pascal_pose(self.true_rotations), -1)


def _wrapped_abs(daz_deg: np.ndarray) -> np.ndarray:
    return np.abs(180.0 - np.mod(180.0 - np.asarray(daz_deg, np.float64), 360.0))  # |Δaz| in [0, 180]


def sample_view_rotations(input_pose, deltas_deg, noise: EmulatorNoise, rng: np.random.Generator):
    """The rotations the emulator renders for the requested offsets.

    Args:
        input_pose: (a₀, e₀, θ₀) radians, object frame, of the input image's camera.
        deltas_deg: (M, 2) degrees [Δaz, Δel], Zero-1-to-3's relative offsets.
        noise: the knobs (only the pose ones are used).
        rng: draws 1 + 3·M numbers (the tilt, then ε_az, ε_el and the Janus uniforms), whatever the knobs.
    Returns:
        rotations (M, 3, 3) float64 object frame → camera; janus (M,) bool; the tilt ε in degrees.
    """
    a0, e0, t0 = (float(x) for x in input_pose)
    deltas = np.asarray(deltas_deg, dtype=np.float64).reshape(-1, 2)
    num = len(deltas)
    tilt = float(rng.standard_normal()) * noise.orbit_tilt_sigma_deg
    eps_az, eps_el, janus_u = rng.standard_normal(num), rng.standard_normal(num), rng.random(num)
    is_input_view = np.all(deltas == 0, axis=1)
    eps_az = np.where(is_input_view, 0.0, eps_az * noise.sigma_azimuth_deg)
    eps_el = np.where(is_input_view, 0.0, eps_el * noise.sigma_elevation_deg)
    eligible = (_wrapped_abs(deltas[:, 0]) >= noise.janus_min_abs_daz_deg) & ~is_input_view
    janus = eligible & (janus_u < noise.janus_p)
    # the model's believed frame: the input camera at elevation e₀ + ε; G maps the object frame into it
    believed_e0 = np.clip(e0 + np.deg2rad(tilt), -MAX_ABS_ELEVATION, MAX_ABS_ELEVATION)
    G = pascal_pose_to_rotmat(a0, believed_e0, t0).T @ pascal_pose_to_rotmat(a0, e0, t0)
    azimuth = a0 + np.deg2rad(deltas[:, 0] + eps_az + np.where(janus, 180.0, 0.0))
    elevation = np.clip(believed_e0 + np.deg2rad(deltas[:, 1] + eps_el), -MAX_ABS_ELEVATION, MAX_ABS_ELEVATION)
    R = pascal_pose_to_rotmat(azimuth, elevation, np.full(num, t0)) @ G
    return R, janus, tilt


def mirrored_front(shape: Shape) -> Shape:
    """The shape mirrored front to back (y ↦ −y), same faces and paint: seen from behind it shows its front —
    the hallucinated back that repeats the front."""
    v = np.array(shape.vertices, np.float32)
    v[:, 1] *= -1.0
    return Shape(name=f"{shape.name}_mirrored", category=shape.category, vertices=v, faces=shape.faces,
                 face_colors=shape.face_colors)


def emulate_views(shape: Shape, input_pose, deltas_deg, image_size: int, focal_px: float, distance: float,
                  noise: EmulatorNoise, rng: np.random.Generator, prior: Shape | None = None) -> EmulatedViews:
    """Emulated Zero-1-to-3 views of ``shape`` from an input camera at ``input_pose``.

    Args:
        shape: the instance (object frame, unit extent).
        input_pose: (a₀, e₀, θ₀) radians, object frame.
        deltas_deg: (M, 2) degrees [Δaz, Δel].
        image_size: S, output views are S×S; focal_px: focal length in pixels; distance: camera distance in
            object units (Zero-1-to-3 keeps the input's distance).
        noise: the error knobs; ``EmulatorNoise.exact()`` for exact renders of the true orbit.
        rng: the only source of randomness (poses, then hallucination and drift draws, then appearance view by
            view).
        prior: the shape a hallucinated far side is drawn from (another instance of the category); None uses
            the mirrored front for every hallucination.
    Returns:
        :class:`EmulatedViews`.
    """
    deltas = np.asarray(deltas_deg, np.float64).reshape(-1, 2)
    R, janus, tilt = sample_view_rotations(input_pose, deltas, noise, rng)
    num = len(deltas)
    far = _wrapped_abs(deltas[:, 0])
    halluc_u, use_prior_u = rng.random(num), rng.random(num)
    scales = np.exp(noise.scale_drift * rng.standard_normal(num))
    shifts = noise.centre_drift * image_size * rng.standard_normal((num, 2))
    hallucinated = (far >= noise.hallucination_min_abs_daz_deg) & (halluc_u < noise.hallucination_p)
    from_prior = hallucinated & (use_prior_u < 0.5) & (prior is not None)
    is_input_view = np.all(deltas == 0, axis=1)
    scales[is_input_view], shifts[is_input_view] = 1.0, 0.0
    rgb, mask = render_views(shape, R, image_size, focal_px, distance)
    for source, chosen in ((mirrored_front(shape), hallucinated & ~from_prior), (prior, from_prior)):
        if chosen.any():
            alt_rgb, alt_mask = render_views(source, R[chosen], image_size, focal_px, distance)
            rgb[chosen], mask[chosen] = alt_rgb, alt_mask
    images = []
    for i in range(num):
        grow = 1.0 + noise.drift_growth * far[i] / 180.0
        view, view_mask = _drift(rgb[i], mask[i], scales[i], shifts[i])
        view = _lose_detail(view, 1.0 + noise.detail_loss * far[i] / 180.0)
        images.append(apply_appearance_defects(view, view_mask, noise, rng, grow))
    images = np.stack(images) if images else np.zeros((0, image_size, image_size, 3), np.uint8)
    return EmulatedViews(images=images, true_rotations=R, janus=janus, hallucinated=hallucinated,
                         orbit_tilt_deg=tilt)


def _drift(rgb: np.ndarray, mask: np.ndarray, scale: float, shift) -> tuple[np.ndarray, np.ndarray]:
    """Zoom (S, S, 3) float [0, 1] and its mask about the centre by ``scale`` and move them by ``shift`` px."""
    if abs(scale - 1.0) < 1e-9 and not np.any(shift):
        return rgb, mask
    S = rgb.shape[0]
    c = S / 2 - 0.5
    M = np.array([[scale, 0, (1 - scale) * c + shift[0]], [0, scale, (1 - scale) * c + shift[1]]])
    out = cv2.warpAffine(rgb, M, (S, S), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                         borderValue=(1.0, 1.0, 1.0))
    m = cv2.warpAffine(mask.astype(np.uint8), M, (S, S), flags=cv2.INTER_NEAREST, borderValue=0) > 0
    return out, m


def _lose_detail(rgb: np.ndarray, factor: float) -> np.ndarray:
    """Down- and up-sample (S, S, 3) by ``factor`` (≥ 1): the finer detail of far views is lost."""
    if factor <= 1.0 + 1e-6:
        return rgb
    S = rgb.shape[0]
    small = max(4, int(round(S / factor)))
    return cv2.resize(cv2.resize(rgb, (small, small), interpolation=cv2.INTER_AREA), (S, S),
                      interpolation=cv2.INTER_LINEAR)


def render_views(shape: Shape, rotations: np.ndarray, image_size: int, focal_px: float,
                 distance: float) -> tuple[np.ndarray, np.ndarray]:
    """Centred renders on white at ``rotations`` (M, 3, 3) object → camera, the object ``distance`` away on the
    optical axis → rgb (M, S, S, 3) float32 [0, 1], mask (M, S, S) bool."""
    rotations = np.asarray(rotations, np.float64).reshape(-1, 3, 3)
    rgb, mask = [], []
    for start in range(0, len(rotations), RENDER_BATCH):
        R = rotations[start:start + RENDER_BATCH]
        t = np.tile([0.0, 0.0, -distance], (len(R), 1))
        out = render_mesh(shape.vertices, shape.faces, R, t, focal_px, (image_size / 2, image_size / 2),
                          image_size, face_colors=shape.face_colors, background=1.0)
        rgb.append(out.rgb.numpy())
        mask.append(out.mask.numpy())
    if not rgb:
        return np.zeros((0, image_size, image_size, 3), np.float32), np.zeros((0, image_size, image_size), bool)
    return np.concatenate(rgb), np.concatenate(mask)


def apply_appearance_defects(rgb: np.ndarray, mask: np.ndarray, noise: EmulatorNoise,
                             rng: np.random.Generator, grow: float = 1.0) -> np.ndarray:
    """Colour gain and texture field on the object, then blur, each scaled by ``grow`` (the far views' drift);
    rgb (S, S, 3) float [0, 1], mask (S, S) bool → (S, S, 3) uint8. Draws 3 + 3·TEXTURE_GRID² numbers from
    ``rng`` whatever the knobs."""
    size = rgb.shape[0]
    gain = 1.0 + grow * noise.color_shift * rng.standard_normal(3)
    field = rng.standard_normal((TEXTURE_GRID, TEXTURE_GRID, 3)).astype(np.float32)
    out = rgb.astype(np.float32)
    if noise.color_shift > 0 or noise.texture_noise > 0:
        texture = cv2.resize(field, (size, size), interpolation=cv2.INTER_CUBIC) * noise.texture_noise * grow
        defected = np.clip(out * gain.astype(np.float32) + texture, 0.0, 1.0)
        out = np.where(mask[..., None], defected, out)
    if noise.blur_sigma_px > 0:
        out = cv2.GaussianBlur(out, (0, 0), sigmaX=noise.blur_sigma_px * grow, borderType=cv2.BORDER_REPLICATE)
    return np.round(out * 255).clip(0, 255).astype(np.uint8)

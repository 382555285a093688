"""Training augmentations that keep the pose labels exact, plus image resizing.

In-plane rotation. Rotating the camera about its optical axis by φ turns camera coordinates by Rz(φ)
(x_cam' = Rz(φ)·x_cam). With u = f·x/w + cx and v = −f·y/w + cy (v points down) the pixel offsets from the
principal point turn as

    (u' − cx, v' − cy) = [[cos φ, sin φ], [−sin φ, cos φ]] · (u − cx, v − cy),

which is a counter-clockwise rotation *as the image is displayed* (v down) — the same as
``cv2.getRotationMatrix2D(centre, +φ_deg, 1)``. So an image rotated counter-clockwise by φ about its centre has
the rotation ``R' = Rz(φ)·R`` (in the PASCAL convention this adds φ to θ). :func:`rotate_images` applies that
image rotation with ``affine_grid``/``grid_sample`` (batched, on any device) and fills the uncovered corners
with white; :func:`compose_inplane_rotation` gives R'.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from meshpose.geometry.torch_pose import rot_z_t

__all__ = ["augment_views", "rotate_images", "rotate_masks", "compose_inplane_rotation", "rotate_pixels",
           "random_inplane_angles", "random_zooms", "zoomed_uv", "random_paint_ratios", "darkened_paint",
           "color_jitter", "resize_images", "images_to_tensor"]

# The darkest paint a darkened view gets, as a share of its own: white paint (albedo about 0.9) times 0.1 is
# about black paint's albedo (0.05-0.1), so the range spans light to black cars.
DARKEST_PAINT_RATIO = 0.1


def _inverse_affine(angles: torch.Tensor, scale: torch.Tensor | None = None) -> torch.Tensor:
    """(B, 2, 3) ``affine_grid`` matrices: output normalised coords → input coords for a CCW rotation by angles."""
    c, s = torch.cos(angles), torch.sin(angles)
    if scale is not None:
        c, s = c / scale, s / scale
    z = torch.zeros_like(c)
    # Forward (x, y_down) map is [[c, s], [−s, c]]; affine_grid needs its inverse [[c, −s], [s, c]].
    return torch.stack([torch.stack([c, -s, z], -1), torch.stack([s, c, z], -1)], -2)


def rotate_images(images: torch.Tensor, angles: torch.Tensor, fill: float = 1.0,
                  scale: torch.Tensor | None = None) -> torch.Tensor:
    """Rotate images counter-clockwise (as displayed) by ``angles`` about their centre (S/2, S/2).

    Args:
        images: (B, C, H, W) float, e.g. RGB in [0, 1]; H = W for a pure rotation.
        angles: (B,) radians, positive = counter-clockwise on screen, matching R' = Rz(φ)·R.
        fill: value of the pixels that come from outside the input (1.0 = white).
        scale: optional (B,) zoom factors about the centre (> 1 enlarges); NOTE a zoom is not a rotation, the
            projection of the mesh does not follow it (used only as a deliberate crop-scale perturbation).
    Returns:
        (B, C, H, W), bilinear.
    """
    theta = _inverse_affine(angles.to(images.dtype), None if scale is None else scale.to(images.dtype))
    grid = F.affine_grid(theta, list(images.shape), align_corners=False)
    rotated = F.grid_sample(images - fill, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    return rotated + fill


def rotate_masks(masks: torch.Tensor, angles: torch.Tensor) -> torch.Tensor:
    """Rotate (B, H, W) bool masks like :func:`rotate_images` (nearest, outside = False)."""
    theta = _inverse_affine(angles.float())
    x = masks[:, None].float()
    grid = F.affine_grid(theta.to(x.device), list(x.shape), align_corners=False)
    return F.grid_sample(x, grid, mode="nearest", padding_mode="zeros", align_corners=False)[:, 0] > 0.5


def compose_inplane_rotation(R: torch.Tensor, angles: torch.Tensor) -> torch.Tensor:
    """R' = Rz(φ)·R: (B, 3, 3) mesh→camera rotations of the views rotated by ``angles`` (B,) radians."""
    return rot_z_t(angles.to(R.dtype)) @ R


def rotate_pixels(uv: torch.Tensor, angles: torch.Tensor, image_size: int) -> torch.Tensor:
    """Where pixel positions (B, K, 2) land after :func:`rotate_images` by ``angles`` (B,) on an S×S image."""
    centre = image_size / 2.0
    c, s = torch.cos(angles)[:, None], torch.sin(angles)[:, None]
    du, dv = uv[..., 0] - centre, uv[..., 1] - centre
    return torch.stack([c * du + s * dv + centre, -s * du + c * dv + centre], -1)


def random_inplane_angles(n: int, max_deg: float, generator: torch.Generator | None = None) -> torch.Tensor:
    """(n,) angles uniform in [−max_deg, max_deg] degrees, returned in radians (CPU float32)."""
    if max_deg <= 0:
        return torch.zeros(n)
    return (torch.rand(n, generator=generator) * 2.0 - 1.0) * math.radians(max_deg)


def random_zooms(n: int, max_zoom: float, generator: torch.Generator | None = None) -> torch.Tensor | None:
    """(n,) zoom factors log-uniform in [1/(1 + max_zoom), 1 + max_zoom] (CPU float32), or None when max_zoom is 0."""
    if max_zoom <= 0:
        return None
    half = math.log1p(max_zoom)
    return torch.exp((torch.rand(n, generator=generator) * 2.0 - 1.0) * half)


def zoomed_uv(uv: torch.Tensor, zooms: torch.Tensor | None, centre: tuple[float, float]) -> torch.Tensor:
    """(B, K, 2) pixel coordinates moved as a zoom by ``zooms`` (B,) about ``centre`` (the image centre, where
    :func:`rotate_images` zooms) moves the image under them: centre + z·(uv − centre); unchanged for None."""
    if zooms is None:
        return uv
    c = uv.new_tensor(centre)
    return c + zooms.to(uv.device, uv.dtype)[:, None, None] * (uv - c)


def random_paint_ratios(n: int, probability: float, generator: torch.Generator | None = None
                        ) -> torch.Tensor | None:
    """(n,) paint brightness ratios (CPU float32): with ``probability`` log-uniform in [DARKEST_PAINT_RATIO, 1],
    otherwise 1 (unchanged); None, drawing nothing from ``generator``, when ``probability`` is 0."""
    if probability <= 0:
        return None
    darken = torch.rand(n, generator=generator) < probability
    ratios = torch.exp(torch.rand(n, generator=generator) * math.log(DARKEST_PAINT_RATIO))
    return torch.where(darken, ratios, torch.ones(n))


def darkened_paint(images: torch.Tensor, foreground: torch.Tensor, ratios: torch.Tensor | None) -> torch.Tensor:
    """Views of the same objects in darker paint: each image's paint pixels scaled by its ratio.

    A pixel is paint when it is foreground and at least half as bright (luminance) as the foreground's median
    pixel: the body covers most of a car's silhouette, so the median is its paint, and glass, tyres and the
    underbody, darker than half of it on a light car, keep their colour. Scaling keeps the shading's ratios
    across faces, so the same shape reads as a darker car (its highlights are dimmed with it).

    Args:
        images: (B, 3, S, S) float RGB in [0, 1]; foreground: (B, S, S) float or bool object masks (> 0.5 =
            object); ratios: (B,) float in (0, 1] (1 = unchanged), or None (the images returned as they are).
    Returns:
        (B, 3, S, S) float, the same dtype and device.
    """
    if ratios is None:
        return images
    mask = foreground.to(images.device) > 0.5  # (B, S, S)
    luma = (0.299 * images[:, 0] + 0.587 * images[:, 1] + 0.114 * images[:, 2])
    median = torch.nanquantile(torch.where(mask, luma, torch.nan).flatten(1), 0.5, dim=1)  # (B,), nan if empty
    paint = mask & (luma >= 0.5 * torch.nan_to_num(median, nan=2.0)[:, None, None])
    scale = torch.where(paint, ratios.to(images.device, images.dtype)[:, None, None], 1.0)
    return images * scale[:, None]


def color_jitter(images: torch.Tensor, strength: float, generator: torch.Generator | None = None) -> torch.Tensor:
    """Per-image brightness/contrast/colour-balance jitter of (B, 3, H, W) [0, 1] images; strength 0 = identity.

    Each image gets a gain ``1 + U(−s, s)``, a contrast ``1 + U(−s, s)`` about its mean and per-channel gains
    ``1 + U(−s/2, s/2)``; the result is clamped to [0, 1]. Labels are unaffected.
    """
    if strength <= 0:
        return images
    b = images.shape[0]

    def uniform(*shape, half):
        return ((torch.rand(*shape, generator=generator) * 2.0 - 1.0) * half).to(images.device, images.dtype)

    gain = 1.0 + uniform(b, 1, 1, 1, half=strength)
    contrast = 1.0 + uniform(b, 1, 1, 1, half=strength)
    channel = 1.0 + uniform(b, 3, 1, 1, half=strength / 2)
    mean = images.mean(dim=(1, 2, 3), keepdim=True)
    out = ((images - mean) * contrast + mean) * gain * channel
    return out.clamp(0.0, 1.0)


def resize_images(images: np.ndarray, size: int) -> np.ndarray:
    """(N, H, W, 3) uint8 → (N, size, size, 3) uint8 (cv2 INTER_AREA down, INTER_LINEAR up); no copy if equal."""
    images = np.asarray(images)
    if images.ndim != 4 or images.shape[-1] != 3:
        raise ValueError(f"images must be (N, H, W, 3), got {images.shape}")
    if images.shape[1] == size and images.shape[2] == size:
        return images
    interp = cv2.INTER_AREA if images.shape[1] > size else cv2.INTER_LINEAR
    return np.stack([cv2.resize(im, (size, size), interpolation=interp) for im in images])


def images_to_tensor(images: np.ndarray | torch.Tensor, device=None) -> torch.Tensor:
    """(B, H, W, 3) uint8 → (B, 3, H, W) float32 in [0, 1] on ``device``."""
    t = torch.as_tensor(np.asarray(images)) if not isinstance(images, torch.Tensor) else images
    t = t.to(device)
    return t.permute(0, 3, 1, 2).float().div_(255.0)


def augment_views(images: torch.Tensor, R: torch.Tensor, angles: torch.Tensor, color_strength: float = 0.0,
                  generator: torch.Generator | None = None, alpha: torch.Tensor | None = None,
                  backgrounds: torch.Tensor | None = None, zooms: torch.Tensor | None = None,
                  paint_ratios: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """The training augmentation of a batch of posed views, labels kept exact.

    Args:
        images: (B, 3, S, S) float in [0, 1]; R: (B, 3, 3) mesh → camera; angles: (B,) radians (0 = none).
        color_strength: :func:`color_jitter` strength; generator: CPU generator of the jitter draws.
        alpha: optional (B, S, S) float foreground masks of the views (1 = object), rotated with the images;
            needed by ``backgrounds`` and ``paint_ratios``.
        backgrounds: optional (B, 3, S, S) float textures composited behind the rotated object (where alpha is
            0, the rotation's uncovered corners included); a white texture (1.0) leaves an image as it was.
        zooms: optional (B,) zoom factors about the image centre (:func:`random_zooms`); a zoom is not a rotation,
            so the caller moves the projected vertices with :func:`zoomed_uv` to keep the labels exact.
        paint_ratios: optional (B,) paint brightness ratios (:func:`random_paint_ratios`), applied by
            :func:`darkened_paint` before anything else.
    Returns:
        (images', R'): the images with their paint darkened, rotated counter-clockwise by ``angles`` and zoomed by
        ``zooms`` (white fill), composited over ``backgrounds`` and jittered, and ``R' = Rz(angles)·R`` so that
        every vertex projects onto its rotated image location (before the zoom).
    """
    if alpha is None and (backgrounds is not None or paint_ratios is not None):
        raise ValueError("backgrounds and paint_ratios need alpha")
    if paint_ratios is not None:
        images = darkened_paint(images, alpha, paint_ratios)
    angles = angles.to(images.device, images.dtype)
    scale = None if zooms is None else zooms.to(images.device, images.dtype)
    rotate = bool((angles != 0).any()) or scale is not None
    if rotate:
        images = rotate_images(images, angles, scale=scale)
    if backgrounds is not None:
        alpha = alpha.to(images.device, images.dtype)
        if rotate:
            alpha = rotate_images(alpha[:, None], angles, fill=0.0, scale=scale)[:, 0]
        a = alpha[:, None]
        images = a * images + (1.0 - a) * backgrounds.to(images.device, images.dtype)
    images = color_jitter(images, color_strength, generator)
    return images, compose_inplane_rotation(R, angles.to(R.dtype))

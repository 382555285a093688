"""Finding the object in a photo and cropping it for the virtual camera (what a user's photo goes through).

1. **locate**: a given box (x0, y0, x1, y1) is used as is; otherwise the image is segmented with the
   ``threshold`` segmenter when its border is mostly white (a product shot, a synthetic render), else with
   ``grabcut`` started from a centred box (5 % margin), and the box is the mask's bounding box;
2. **crop**: centred on the box centre, the box's long side scaled to a fraction ("fit") of the virtual
   camera's image, white outside the photo, anti-aliased when downscaling (``meshpose.backends.crop``); the
   background inside the crop is kept. A box's size depends on the viewpoint (a car seen from the front has a
   shorter box than from the side), so the predictor tries every fit of :data:`FIT_SEARCH`; :data:`CROP_FIT`
   (200/256, the fit of the training crops) is the single fit. Nor does the object's origin, which the model's
   views are centred on, project to its box's centre; ``SearchSettings.box_centre_shifts_px`` makes the
   predictor also try crops whose centre is shifted from the box's (``crop_object``'s ``shift_px``).
   ``SearchSettings.box_crop_choice`` says which crop is kept (``meshpose.inference.predictor``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from meshpose.backends.crop import CropTransform, centred_crop, mask_bbox
from meshpose.geometry.pose import project_points
from meshpose.imageio import read_image_rgb
from meshpose.model.camera import VirtualCamera

__all__ = ["Box", "CropInfo", "ObjectNotFoundError", "CROP_FIT", "FIT_SEARCH", "WHITE_BORDER_FRACTION", "as_rgb",
           "is_white_background", "locate_object", "crop_object", "check_rotation"]

Box = tuple[float, float, float, float]

CROP_FIT = 0.78  # box long side / virtual image side (200/256, the fit of the training crops)
# Fits tried by the fast mode (BENCHMARKS.md "Predict": box-crop acc30 0.56 at 0.78 alone, 0.92 with the search)
FIT_SEARCH: tuple[float, ...] = tuple(round(0.50 + 0.04 * i, 2) for i in range(11))
WHITE_BORDER_FRACTION = 0.8  # border pixels that must be near-white (≥ 235 in every channel) for 'threshold'
WHITE_LEVEL = 235


class ObjectNotFoundError(ValueError):
    """No object could be located in the image (``reason`` from the segmenter); give a box instead."""

    def __init__(self, reason: str):
        super().__init__(f"no object located ({reason}); pass a box (x0,y0,x1,y1)")
        self.reason = reason


@dataclass(frozen=True)
class CropInfo:
    """Where the object was found and how the image was cropped for the virtual camera.

    Attributes:
        box: (x0, y0, x1, y1) float pixels of the original image (pixel-centre convention, x1/y1 exclusive edges).
        located_by: 'box' (given), 'threshold' or 'grabcut' (segmented), 'known' (the annotation's camera).
        transform: original → crop pixels, ``crop_uv = scale·uv + offset``.
        camera: the virtual camera of the crop (image_size S, focal_px, distance).
        image_shape: (H, W) of the original image.
        mask: (H, W) bool segmentation mask when segmented, else None.
        fit: the box's long side as a fraction of the crop's side (the one chosen when several were tried).
    """

    box: Box
    located_by: str
    transform: CropTransform
    camera: VirtualCamera
    image_shape: tuple[int, int]
    mask: np.ndarray | None = field(default=None, repr=False, compare=False)
    fit: float | None = None

    @property
    def focal_px(self) -> float:
        """Focal length of the crop's camera in original-image pixels, ``f / scale``."""
        return self.camera.focal_px / self.transform.scale

    @property
    def principal(self) -> tuple[float, float]:
        """Principal point of the crop's camera in original-image pixels: the crop centre mapped back."""
        S = self.camera.image_size
        u, v = self.transform.invert([S / 2.0, S / 2.0])
        return float(u), float(v)

    def project(self, points, rotation) -> np.ndarray:
        """Object-frame points (N, 3) at ``rotation`` (3, 3, frame → camera) → (N, 2) original-image pixels (u, v).

        Equal to projecting with the crop's camera and mapping back with ``transform.invert``."""
        uv, _ = project_points(np.asarray(points, float), np.asarray(rotation, float),
                               np.array([0.0, 0.0, -self.camera.distance]), self.focal_px, np.array(self.principal))
        return uv

    def to_dict(self) -> dict[str, Any]:
        """JSON-able summary (no mask)."""
        return {"box": [float(b) for b in self.box], "located_by": self.located_by,
                "crop_scale": float(self.transform.scale),
                "crop_offset": [float(self.transform.offset_u), float(self.transform.offset_v)],
                "crop_size": int(self.camera.image_size), "focal_px": float(self.focal_px),
                "principal": list(self.principal), "distance": float(self.camera.distance),
                "fit": None if self.fit is None else float(self.fit)}


def as_rgb(image) -> tuple[np.ndarray, float]:
    """An image path or array → ((H, W, 3) uint8 RGB, downscale factor applied on reading).

    Arrays: (H, W) gray, (H, W, 3) RGB or (H, W, 4) RGBA (composited on white), uint8. Paths are read with
    :func:`meshpose.imageio.read_image_rgb` (raises ``ImageReadError``; images over 4096 px are downscaled)."""
    if isinstance(image, (str, Path)):
        loaded = read_image_rgb(image)
        return loaded.image, loaded.downscale
    a = np.asarray(image)
    if a.dtype != np.uint8:
        raise ValueError(f"image must be uint8, got {a.dtype}")
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, axis=2)
    elif a.ndim == 3 and a.shape[2] == 4:
        alpha = a[..., 3:4].astype(np.float32) / 255.0
        a = np.clip(a[..., :3] * alpha + 255.0 * (1 - alpha) + 0.5, 0, 255).astype(np.uint8)
    if a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"image must be (H, W, 3) RGB, got shape {a.shape}")
    return np.ascontiguousarray(a), 1.0


def is_white_background(image: np.ndarray, fraction: float = WHITE_BORDER_FRACTION) -> bool:
    """True when at least ``fraction`` of the border pixels of (H, W, 3) uint8 are near-white (all ≥ 235)."""
    border = np.concatenate([image[0], image[-1], image[:, 0], image[:, -1]])
    return float(np.mean(border.min(axis=1) >= WHITE_LEVEL)) >= fraction


def locate_object(image: np.ndarray, box: Box | None = None) -> tuple[Box, str, np.ndarray | None]:
    """The object's box in (H, W, 3) uint8 RGB → (box (x0, y0, x1, y1) px, located_by, mask or None).

    A given box is checked and returned. Otherwise: 'threshold' segmentation on a white background, 'grabcut'
    from a centred box else (or when thresholding finds nothing); the box is the mask's bounding box.
    Raises :class:`ObjectNotFoundError` when segmentation finds nothing usable."""
    if box is not None:
        x0, y0, x1, y1 = (float(b) for b in box)
        if not (np.isfinite([x0, y0, x1, y1]).all() and x1 > x0 and y1 > y0):
            raise ValueError(f"box must be (x0, y0, x1, y1) with x1 > x0 and y1 > y0, got {tuple(box)}")
        return (x0, y0, x1, y1), "box", None
    from meshpose.backends.segment import build_segmenter

    methods = ["threshold", "grabcut"] if is_white_background(image) else ["grabcut"]
    reasons = []
    for name in methods:
        result = build_segmenter(name)(image, None)
        if result.ok:
            j0, i0, j1, i1 = mask_bbox(result.mask)
            return (float(j0), float(i0), float(j1 + 1), float(i1 + 1)), name, result.mask
        reasons.append(f"{name}: {result.reject_reason}")
    raise ObjectNotFoundError("; ".join(reasons))


def crop_object(image: np.ndarray, box: Box, camera: VirtualCamera, fit: float = CROP_FIT,
                shift_px: tuple[float, float] = (0.0, 0.0)) -> tuple[np.ndarray, CropTransform]:
    """Crop (H, W, 3) uint8 so the box centre is the image centre and its long side ``fit``·S pixels.

    shift_px: (du, dv) crop pixels the crop's centre is moved by from the box centre (the box then lies that much
    up and to the left of the crop's centre). Returns the (S, S, 3) uint8 crop (white outside the photo) and the
    original → crop :class:`CropTransform`."""
    S = camera.image_size
    x0, y0, x1, y1 = box
    scale = fit * S / max(x1 - x0, y1 - y0)
    du, dv = (float(s) for s in shift_px)
    return centred_crop(image, ((x0 + x1) / 2.0 + du / scale, (y0 + y1) / 2.0 + dv / scale), scale, S)


def check_rotation(A, what: str = "alignment") -> np.ndarray:
    """A 3×3 rotation (9 values accepted) as float64, or ValueError."""
    A = np.asarray(A, dtype=np.float64)
    if A.size != 9:
        raise ValueError(f"{what} must be a 3×3 rotation, got shape {A.shape}")
    A = A.reshape(3, 3)
    if not (np.isfinite(A).all() and np.allclose(A @ A.T, np.eye(3), atol=1e-4) and np.linalg.det(A) > 0):
        raise ValueError(f"{what} is not a rotation (orthonormal, det +1): {A.tolist()}")
    return A

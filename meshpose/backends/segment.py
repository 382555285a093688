"""Segmenters for the segment stage: ``threshold``, ``grabcut`` (OpenCV) and ``sam_onnx`` (SAM / MobileSAM).

Every segmenter is a callable ``(image (H,W,3) uint8 RGB, box (x0,y0,x1,y1) px | None) -> SegmentResult``.
Boxes are in the pixel-centre convention: u ∈ [0, W] (column), v ∈ [0, H] (row); x1/y1 exclusive edges.
Each result carries quality figures and, when nothing usable is found, a reject reason instead of a mask:

- ``area_fraction``: mask pixels / image pixels;
- ``border_contact``: fraction of the image's border pixels covered by the mask;
- ``sides_touched``: how many of the 4 image sides the mask touches.

Reject reasons: ``"no object found"``, ``"mask touches the border on all sides"``,
``"mask too small (area fraction x < min)"``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from meshpose.backends.shadow import STUDIO_SHADOW, ShadowSettings, ground_shadow

__all__ = [
    "SegmentResult",
    "Segmenter",
    "build_segmenter",
    "SEGMENTERS",
    "ThresholdSegmenter",
    "GrabCutSegmenter",
    "SamOnnxSegmenter",
    "mask_quality",
    "finalize_mask",
    "sam_preprocess",
    "sam_resized_shape",
    "sam_prompt",
]

Box = tuple[float, float, float, float]


@dataclass
class SegmentResult:
    """``mask`` (H, W) bool or ``None`` when rejected; ``quality`` figures; ``reject_reason`` or ``None``."""

    mask: np.ndarray | None
    quality: dict[str, float] = field(default_factory=dict)
    reject_reason: str | None = None

    @property
    def ok(self) -> bool:
        return self.mask is not None and self.reject_reason is None


Segmenter = Callable[[np.ndarray, Box | None], SegmentResult]


def _check_image(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"segmenter: image must be (H,W,3) uint8 RGB, got {image.shape} {image.dtype}")
    return image


def mask_quality(mask: np.ndarray) -> dict[str, float]:
    """Quality figures of an (H, W) bool mask: area_fraction, border_contact, sides_touched (see module doc)."""
    mask = np.asarray(mask, dtype=bool)
    sides = [mask[0, :], mask[-1, :], mask[:, 0], mask[:, -1]]
    border = np.concatenate(sides)
    return {
        "area_fraction": float(mask.mean()),
        "border_contact": float(border.mean()),
        "sides_touched": float(sum(bool(s.any()) for s in sides)),
    }


def largest_component(mask: np.ndarray) -> np.ndarray:
    """The largest 8-connected component of an (H, W) bool mask (empty stays empty)."""
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    if n <= 1:
        return np.zeros_like(mask, dtype=bool)
    best = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    return labels == best


def fill_holes(mask: np.ndarray) -> np.ndarray:
    """Fill the background regions of an (H, W) bool mask that do not reach the image border."""
    inv = (~mask).astype(np.uint8)
    n, labels = cv2.connectedComponents(inv, connectivity=4)
    border_labels = np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]]))
    holes = (inv > 0) & ~np.isin(labels, border_labels)
    return mask | holes


def finalize_mask(mask: np.ndarray, min_area: float, keep_largest: bool = True) -> SegmentResult:
    """Largest component + hole filling, then quality figures and the reject rules of the module doc."""
    mask = np.asarray(mask, dtype=bool)
    if keep_largest:
        mask = largest_component(mask)
    if not mask.any():
        return SegmentResult(None, mask_quality(mask), "no object found")
    mask = fill_holes(mask)
    quality = mask_quality(mask)
    if quality["sides_touched"] >= 4:
        return SegmentResult(None, quality, "mask touches the border on all sides")
    if quality["area_fraction"] < min_area:
        return SegmentResult(
            None, quality, f"mask too small (area fraction {quality['area_fraction']:.4g} < {min_area:.4g})"
        )
    return SegmentResult(mask, quality, None)


def _box_to_int(box: Box, height: int, width: int) -> tuple[int, int, int, int]:
    """Continuous (x0, y0, x1, y1) → clipped integer pixel range [c0, c1) × [r0, r1)."""
    x0, y0, x1, y1 = (float(b) for b in box)
    c0, r0 = max(int(np.floor(x0)), 0), max(int(np.floor(y0)), 0)
    c1, r1 = min(int(np.ceil(x1)), width), min(int(np.ceil(y1)), height)
    if c1 <= c0 or r1 <= r0:
        raise ValueError(f"segmenter: empty box {box} for a {width}x{height} image")
    return c0, r0, c1, r1


class ThresholdSegmenter:
    """Non-white pixels (any channel below ``255 − tolerance``) less the ground shadow, open/close cleanup,
    largest component.

    ``box`` (optional) restricts the search to the box. ``kernel``: odd structuring element size in px.
    ``shadow``: how to find the backdrop's shadow (:func:`meshpose.backends.shadow.ground_shadow`), which a
    plain threshold keeps as object; ``None`` keeps it.
    """

    def __init__(self, tolerance: int = 20, kernel: int = 3, min_area: float = 0.002,
                 shadow: ShadowSettings | None = STUDIO_SHADOW):
        self.tolerance, self.kernel, self.min_area = int(tolerance), int(kernel), float(min_area)
        self.shadow = shadow

    def __call__(self, image: np.ndarray, box: Box | None = None) -> SegmentResult:
        image = _check_image(image)
        fg = (255 - image.min(axis=2).astype(np.int16)) > self.tolerance
        if self.shadow is not None:
            fg &= ~ground_shadow(image, fg, self.shadow)
        if box is not None:
            c0, r0, c1, r1 = _box_to_int(box, *image.shape[:2])
            inside = np.zeros_like(fg)
            inside[r0:r1, c0:c1] = True
            fg &= inside
        if self.kernel > 1:
            k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (self.kernel, self.kernel))
            m = cv2.morphologyEx(fg.astype(np.uint8), cv2.MORPH_OPEN, k)
            fg = cv2.morphologyEx(m, cv2.MORPH_CLOSE, k) > 0
        return finalize_mask(fg, self.min_area)


class GrabCutSegmenter:
    """OpenCV GrabCut initialised from ``box`` (or a centred box covering ``1 − 2·default_margin`` per side).

    The image is downscaled so its long side is at most ``max_side`` px for GrabCut (speed), and the mask is
    resized back with nearest neighbour.
    """

    def __init__(self, iterations: int = 5, default_margin: float = 0.05, max_side: int = 400, min_area: float = 0.002):
        self.iterations, self.default_margin = int(iterations), float(default_margin)
        self.max_side, self.min_area = int(max_side), float(min_area)

    def __call__(self, image: np.ndarray, box: Box | None = None) -> SegmentResult:
        image = _check_image(image)
        height, width = image.shape[:2]
        if box is None:
            mu, mv = self.default_margin * width, self.default_margin * height
            box = (mu, mv, width - mu, height - mv)
        s = min(1.0, self.max_side / max(height, width))
        small = image if s == 1.0 else cv2.resize(image, (max(1, round(width * s)), max(1, round(height * s))),
                                                  interpolation=cv2.INTER_AREA)
        sh, sw = small.shape[:2]
        c0, r0, c1, r1 = _box_to_int(tuple(b * s for b in box), sh, sw)
        gc_mask = np.zeros((sh, sw), np.uint8)
        bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
        rect = (c0, r0, max(c1 - c0, 1), max(r1 - r0, 1))
        try:
            cv2.grabCut(cv2.cvtColor(small, cv2.COLOR_RGB2BGR), gc_mask, rect, bgd, fgd, self.iterations,
                        cv2.GC_INIT_WITH_RECT)
        except cv2.error:  # degenerate models (e.g. a flat image): nothing to separate
            return finalize_mask(np.zeros((height, width), bool), self.min_area)
        fg = (gc_mask == cv2.GC_FGD) | (gc_mask == cv2.GC_PR_FGD)
        if s != 1.0:
            fg = cv2.resize(fg.astype(np.uint8), (width, height), interpolation=cv2.INTER_NEAREST) > 0
        return finalize_mask(fg, self.min_area)


# ----------------------------------------------------------------------------------------------- SAM (ONNX)
SAM_IMAGE_SIZE = 1024
SAM_PIXEL_MEAN = np.array([123.675, 116.28, 103.53], dtype=np.float32)
SAM_PIXEL_STD = np.array([58.395, 57.12, 57.375], dtype=np.float32)
SAM_ENCODER_INPUTS = {"input_image": 4}
SAM_ENCODER_OUTPUTS = {"image_embeddings": 4}
SAM_DECODER_INPUTS = {
    "image_embeddings": 4,
    "point_coords": 3,
    "point_labels": 2,
    "mask_input": 4,
    "has_mask_input": 1,
    "orig_im_size": 1,
}
SAM_DECODER_OUTPUTS = {"masks": 4, "iou_predictions": 2, "low_res_masks": 4}


def sam_resized_shape(height: int, width: int, long_side: int = SAM_IMAGE_SIZE) -> tuple[int, int]:
    """SAM ``ResizeLongestSide.get_preprocess_shape``: (new_h, new_w) = int(h·s + 0.5), s = long/max(h, w)."""
    scale = long_side * 1.0 / max(height, width)
    return int(height * scale + 0.5), int(width * scale + 0.5)


def sam_preprocess(image: np.ndarray, long_side: int = SAM_IMAGE_SIZE) -> np.ndarray:
    """(H, W, 3) uint8 RGB → (1, 3, 1024, 1024) float32 as SAM's predictor does.

    PIL bilinear resize of the long side to 1024 (segment-anything resizes a PIL image with torchvision's
    default, bilinear), ImageNet mean/std on 0–255, zero padding at the bottom/right (after normalising).
    """
    from PIL import Image

    new_h, new_w = sam_resized_shape(*image.shape[:2], long_side)
    resized = np.asarray(Image.fromarray(image).resize((new_w, new_h), Image.BILINEAR), dtype=np.float32)
    x = (resized - SAM_PIXEL_MEAN) / SAM_PIXEL_STD
    out = np.zeros((1, 3, long_side, long_side), np.float32)
    out[0, :, :new_h, :new_w] = x.transpose(2, 0, 1)
    return out


def sam_prompt(
    height: int, width: int, box: Box | None, long_side: int = SAM_IMAGE_SIZE, box_padding_point: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """Decoder ``point_coords`` (1, N, 2) float32 in the 1024 frame and ``point_labels`` (1, N) float32.

    Box → its corners with labels 2, 3 (SAM's predictor adds no padding point when a box is given;
    ``box_padding_point=True`` appends (0, 0) label −1 as some ONNX examples do). No box → the image centre,
    label 1, plus the padding point (0, 0) label −1, as SAM's ONNX example. Coordinates are scaled per axis by
    (new_w / w, new_h / h) like ``ResizeLongestSide.apply_coords``.
    """
    if box is not None:
        x0, y0, x1, y1 = (float(b) for b in box)
        coords = [[x0, y0], [x1, y1]]
        labels = [2.0, 3.0]
        if box_padding_point:
            coords.append([0.0, 0.0])
            labels.append(-1.0)
    else:
        coords = [[width / 2.0, height / 2.0], [0.0, 0.0]]
        labels = [1.0, -1.0]
    coords = np.asarray(coords, dtype=np.float64)
    new_h, new_w = sam_resized_shape(height, width, long_side)
    coords[:, 0] *= new_w / width
    coords[:, 1] *= new_h / height
    # The padding point stays at (0, 0) under the scaling, as in SAM.
    return coords[None].astype(np.float32), np.asarray(labels, np.float32)[None]


class SamOnnxSegmenter:
    """SAM / MobileSAM ONNX pair: encoder ``input_image`` → ``image_embeddings``; decoder as segment-anything's
    ``scripts/export_onnx_model.py``. Prompted by the box when given, else by the image centre; the mask with
    the highest ``iou_predictions`` is thresholded at 0 (SAM's ``mask_threshold``) and post-processed like the
    classical segmenters. Extra quality figure: ``sam_iou`` (the chosen predicted IoU).
    """

    def __init__(
        self,
        encoder_path: str | Path,
        decoder_path: str | Path,
        providers=None,
        min_area: float = 0.002,
        keep_largest: bool = True,
        box_padding_point: bool = False,
    ):
        from .onnx_session import open_onnx_session

        self.encoder = open_onnx_session(encoder_path, SAM_ENCODER_INPUTS, SAM_ENCODER_OUTPUTS, providers)
        self.decoder = open_onnx_session(decoder_path, SAM_DECODER_INPUTS, SAM_DECODER_OUTPUTS, providers)
        self.min_area, self.keep_largest = float(min_area), bool(keep_largest)
        self.box_padding_point = bool(box_padding_point)

    def embed(self, image: np.ndarray) -> np.ndarray:
        """(H, W, 3) uint8 → image embeddings (1, 256, 64, 64) float32."""
        return self.encoder.run(["image_embeddings"], {"input_image": sam_preprocess(image)})[0]

    def __call__(self, image: np.ndarray, box: Box | None = None) -> SegmentResult:
        image = _check_image(image)
        height, width = image.shape[:2]
        coords, labels = sam_prompt(height, width, box, box_padding_point=self.box_padding_point)
        masks, iou = self.decoder.run(
            ["masks", "iou_predictions"],
            {
                "image_embeddings": self.embed(image),
                "point_coords": coords,
                "point_labels": labels,
                "mask_input": np.zeros((1, 1, 256, 256), np.float32),
                "has_mask_input": np.zeros((1,), np.float32),
                "orig_im_size": np.array([height, width], np.float32),
            },
        )
        best = int(np.argmax(iou[0]))
        logits = masks[0, best]
        if logits.shape != (height, width):
            raise ValueError(f"sam_onnx: decoder returned masks of shape {logits.shape}, expected {(height, width)}")
        result = finalize_mask(logits > 0.0, self.min_area, self.keep_largest)
        result.quality["sam_iou"] = float(iou[0, best])
        return result


SEGMENTERS: dict[str, Callable[..., Segmenter]] = {
    "threshold": ThresholdSegmenter,
    "grabcut": GrabCutSegmenter,
    "sam_onnx": SamOnnxSegmenter,
}


def build_segmenter(name: str, **options) -> Segmenter:
    """Registry: ``threshold`` | ``grabcut`` | ``sam_onnx`` (options: encoder_path, decoder_path, providers)."""
    try:
        builder = SEGMENTERS[name]
    except KeyError:
        raise ValueError(f"unknown segmenter {name!r}; choose from {sorted(SEGMENTERS)}") from None
    return builder(**options)

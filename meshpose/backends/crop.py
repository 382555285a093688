"""Crop an object onto a white canvas the way Zero-1-to-3's reference preprocessing does.

White background outside the mask, the mask's bounding box scaled so that its longer side is ``fit`` pixels,
centred on an ``out_size``×``out_size`` white canvas (reference: 200 px in 256).

Pixel-centre convention (CONTRACTS.md): pixel (row i, column j) has its centre at (u, v) = (j + 0.5, i + 0.5), so
an image of width W spans u ∈ [0, W]. The bounding box of a mask whose columns are j0..j1 is u ∈ [j0, j1 + 1].
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["CropTransform", "crop_on_white", "white_outside", "whitened_crops", "centred_crop", "mask_bbox",
           "warp_to_canvas", "warp_mask", "centred_transform"]


@dataclass(frozen=True)
class CropTransform:
    """Similarity without rotation from original pixel coordinates to crop pixel coordinates.

    ``crop_uv = scale · orig_uv + (offset_u, offset_v)``, both in the pixel-centre convention (u column, v row).
    """

    scale: float
    offset_u: float
    offset_v: float

    def apply(self, uv) -> np.ndarray:
        """Map original (..., 2) [u, v] pixel coordinates → crop coordinates (float64)."""
        uv = np.asarray(uv, dtype=np.float64)
        return uv * self.scale + np.array([self.offset_u, self.offset_v])

    def invert(self, uv) -> np.ndarray:
        """Map crop (..., 2) [u, v] pixel coordinates → original coordinates (float64)."""
        uv = np.asarray(uv, dtype=np.float64)
        return (uv - np.array([self.offset_u, self.offset_v])) / self.scale

    def then(self, other: CropTransform) -> CropTransform:
        """This transform followed by ``other`` (e.g. crop A → original → crop B is ``A⁻¹`` then B)."""
        return CropTransform(self.scale * other.scale, other.scale * self.offset_u + other.offset_u,
                             other.scale * self.offset_v + other.offset_v)

    def inverse(self) -> CropTransform:
        """Crop → original."""
        return CropTransform(1.0 / self.scale, -self.offset_u / self.scale, -self.offset_v / self.scale)

    def cv2_matrix(self) -> np.ndarray:
        """(2, 3) float64 affine for ``cv2.warpAffine`` (OpenCV indexes pixel centres at integers)."""
        s = self.scale
        return np.array(
            [[s, 0.0, self.offset_u + 0.5 * s - 0.5], [0.0, s, self.offset_v + 0.5 * s - 0.5]], dtype=np.float64
        )


def mask_bbox(mask: np.ndarray) -> tuple[int, int, int, int]:
    """(j0, i0, j1, i1) inclusive column/row extent of a non-empty (H, W) bool mask."""
    rows = np.flatnonzero(mask.any(axis=1))
    cols = np.flatnonzero(mask.any(axis=0))
    if rows.size == 0:
        raise ValueError("crop_on_white: the mask is empty")
    return int(cols[0]), int(rows[0]), int(cols[-1]), int(rows[-1])


def white_outside(image: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 copy of ``image`` with white (255) wherever the (H, W) bool ``mask`` is False: the object
    alone on white, as Zero-1-to-3's input (and so every view generated from it) shows it."""
    return np.where(np.asarray(mask, bool)[..., None], image, np.uint8(255)).astype(np.uint8)


def whitened_crops(crops: np.ndarray, masks) -> np.ndarray:
    """(N, S, S, 3) uint8: each crop :func:`white_outside` its (S, S) bool mask of ``masks`` (N entries); a crop
    whose mask is None or empty stays as it is (nothing says where its object is)."""
    return np.stack([crop if mask is None or not np.any(mask) else white_outside(crop, mask)
                     for crop, mask in zip(crops, masks, strict=True)])


def crop_on_white(
    image: np.ndarray, mask: np.ndarray, out_size: int = 256, fit: int = 200
) -> tuple[np.ndarray, CropTransform]:
    """Crop ``image`` (H, W, 3) uint8 RGB to the (H, W) bool ``mask`` on white.

    Returns ``crop`` (out_size, out_size, 3) uint8 with white (255) outside the mask, and the
    :class:`CropTransform` original → crop. The box's longer side becomes ``fit`` px and its centre the canvas
    centre (out_size/2, out_size/2). Downscaling is anti-aliased (Gaussian pre-blur of σ = 0.4/scale),
    resampling is bilinear.
    """
    image = np.asarray(image)
    mask = np.asarray(mask, dtype=bool)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"crop_on_white: image must be (H,W,3) uint8, got {image.shape} {image.dtype}")
    if mask.shape != image.shape[:2]:
        raise ValueError(f"crop_on_white: mask shape {mask.shape} != image shape {image.shape[:2]}")
    j0, i0, j1, i1 = mask_bbox(mask)
    width, height = j1 + 1 - j0, i1 + 1 - i0
    scale = float(fit) / float(max(width, height))
    return centred_crop(white_outside(image, mask), (0.5 * (j0 + j1 + 1), 0.5 * (i0 + i1 + 1)), scale, out_size,
                        blur_below=1.0)


def centred_crop(image: np.ndarray, centre_uv, scale: float, size: int,
                 blur_below: float = 0.8) -> tuple[np.ndarray, CropTransform]:
    """The (size, size, 3) uint8 crop of ``image`` (H, W, 3) uint8 in which the original point ``centre_uv``
    (pixels, u column, v row) is the crop's centre and one original pixel spans ``scale`` crop pixels; white
    outside the photo. Returns (crop, the original → crop :class:`CropTransform`). Every crop of the pipeline
    (segment's, evaluate's known-camera test crops, ``pipeline predict``'s box crops) is made here."""
    transform = centred_transform(centre_uv, scale, size)
    return warp_to_canvas(image, transform, size, blur_below=blur_below), transform


def centred_transform(centre_uv, scale: float, size: int) -> CropTransform:
    """The original → crop transform of :func:`centred_crop`: ``centre_uv`` to the centre of a ``size`` crop, one
    original pixel spanning ``scale`` crop pixels."""
    cu, cv = (float(c) for c in centre_uv)
    return CropTransform(float(scale), size / 2.0 - scale * cu, size / 2.0 - scale * cv)


def warp_to_canvas(image: np.ndarray, transform: CropTransform, size: int, blur_below: float = 1.0) -> np.ndarray:
    """``image`` (H, W, 3) uint8 mapped by ``transform`` onto a (size, size, 3) uint8 canvas, white outside it.

    Bilinear resampling; when ``transform.scale < blur_below`` the image is first anti-aliased with a Gaussian of
    σ = 0.4/scale, only over the part that lands on the canvas (plus a 3σ margin) so large photos stay cheap.
    ``image`` is not modified."""
    scale = transform.scale
    matrix = transform.cv2_matrix()
    src = image
    if scale < blur_below:
        margin = int(np.ceil(3 * 0.4 / scale)) + 2
        lo_u, lo_v = transform.invert([0.0, 0.0])
        hi_u, hi_v = transform.invert([float(size), float(size)])
        r0, r1 = max(int(np.floor(lo_v)) - margin, 0), min(int(np.ceil(hi_v)) + margin, image.shape[0])
        c0, c1 = max(int(np.floor(lo_u)) - margin, 0), min(int(np.ceil(hi_u)) + margin, image.shape[1])
        if r1 <= r0 or c1 <= c0:  # the canvas sees none of the photo
            return np.full((size, size, 3), 255, np.uint8)
        src = cv2.GaussianBlur(np.ascontiguousarray(image[r0:r1, c0:c1]), (0, 0), 0.4 / scale,
                               borderType=cv2.BORDER_REPLICATE)
        matrix = matrix.copy()
        matrix[:, 2] += matrix[:, :2] @ np.array([c0, r0], dtype=np.float64)  # the region's origin moved
    return cv2.warpAffine(src, matrix, (size, size), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                          borderValue=(255, 255, 255))


def warp_mask(mask: np.ndarray, transform: CropTransform, size: int | tuple[int, int]) -> np.ndarray:
    """(H, W) bool ``mask`` mapped by ``transform`` onto a (size, size) — or (rows, cols) = ``size`` — bool canvas
    (nearest neighbour; False outside the source): the object's mask in a crop made with the same transform."""
    rows, cols = (size, size) if isinstance(size, int) else size
    warped = cv2.warpAffine(np.asarray(mask, np.uint8), transform.cv2_matrix(), (int(cols), int(rows)),
                            flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return warped > 0

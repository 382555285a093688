"""Ground shadows on a plain backdrop: the pixels a threshold segmenter takes for the object that are only the
backdrop in shadow.

A cast shadow keeps the colour of the surface it falls on and lowers its brightness: in the brightness /
chromaticity decomposition of background subtraction (Horprasert, Harwood & Davis, "A statistical approach for
real-time robust background subtraction and shadow detection", ICCV Frame-Rate Workshop 1999) a shadow pixel ``I``
is ``α·B`` for the backdrop colour ``B`` with brightness ``α < 1`` and a small chromaticity distortion
``‖I − α·B‖ / ‖α·B‖``. Grey paint (silver, white and grey cars) passes that test too, so colour alone would cut
such cars apart. What separates them is the outline: a soft shadow fades into the backdrop, an object's
silhouette is a step. A shadow pixel is therefore one that passes the colour test *and* is reachable from the
image border through background or shadow-coloured pixels without crossing a strong (Canny) edge.

The backdrop colour is the median of the image's border pixels; on a backdrop that is not plain (their spread
above :attr:`ShadowSettings.max_backdrop_spread`, e.g. a street) nothing is called shadow.
Settings were chosen on the synthetic world's validation split (BENCHMARKS.md, "shadow-free masks").
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["ShadowSettings", "STUDIO_SHADOW", "backdrop_colour", "ground_shadow"]


@dataclass(frozen=True)
class ShadowSettings:
    """brightness: (lo, hi) range of α = I·B / B·B a shadow may have (1 = the backdrop itself); max_chroma: the
    largest chromaticity distortion of a shadow pixel; canny: (low, high) hysteresis thresholds of the edges a
    shadow may not cross (OpenCV's Sobel-magnitude units, on the grey image after a 3 × 3 Gaussian blur);
    edge_dilation: the edges' half-width in pixels (closes one-pixel gaps in an outline); min_gap: the narrowest
    opening, in pixels, the flood from the border passes (an outline broken where paint and shadow are equally
    bright leaves a narrow gap; 1 = any opening); max_backdrop_spread: the largest median absolute deviation of
    the border pixels (fraction of full scale, per channel) for the backdrop to count as plain."""

    brightness: tuple[float, float] = (0.45, 0.97)
    max_chroma: float = 0.02
    canny: tuple[int, int] = (40, 100)
    edge_dilation: int = 1
    max_backdrop_spread: float = 0.04
    min_gap: int = 5


STUDIO_SHADOW = ShadowSettings()  # the defaults, chosen on the synthetic world's validation split


def _border(image: np.ndarray) -> np.ndarray:
    return np.concatenate([image[0], image[-1], image[:, 0], image[:, -1]])


def backdrop_colour(image: np.ndarray) -> tuple[np.ndarray, float]:
    """(H, W, 3) uint8 RGB → (backdrop colour (3,) float32 in [0, 1], the border's spread: the largest per-channel
    median absolute deviation of the border pixels, same units)."""
    border = _border(np.asarray(image)).astype(np.float32) / 255.0
    colour = np.median(border, axis=0)
    spread = float(np.max(np.median(np.abs(border - colour), axis=0)))
    return colour, spread


def ground_shadow(image: np.ndarray, foreground: np.ndarray, settings: ShadowSettings = STUDIO_SHADOW
                  ) -> np.ndarray:
    """The pixels of ``foreground`` ((H, W) bool, e.g. a threshold segmenter's non-backdrop pixels) that are the
    backdrop in shadow, (H, W) bool (module docstring); all False when the backdrop is not plain.

    image: (H, W, 3) uint8 RGB."""
    image = np.asarray(image)
    foreground = np.asarray(foreground, bool)
    colour, spread = backdrop_colour(image)
    if spread > settings.max_backdrop_spread or float(colour @ colour) < 1e-6:
        return np.zeros_like(foreground)
    pixels = image.astype(np.float32) / 255.0
    alpha = (pixels @ colour) / float(colour @ colour)
    distortion = np.linalg.norm(pixels - alpha[..., None] * colour, axis=-1)
    chroma = distortion / np.maximum(alpha * float(np.linalg.norm(colour)), 1e-3)
    lo, hi = settings.brightness
    shadow_coloured = foreground & (alpha > lo) & (alpha < hi) & (chroma < settings.max_chroma)
    grey = cv2.GaussianBlur(cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY), (3, 3), 0)
    edges = cv2.Canny(grey, *settings.canny)
    if settings.edge_dilation > 0:
        side = 2 * settings.edge_dilation + 1
        edges = cv2.dilate(edges, np.ones((side, side), np.uint8))
    passable = ((~foreground | shadow_coloured) & (edges == 0)).astype(np.uint8)
    if settings.min_gap > 1:  # flood through openings at least min_gap wide, then give the edges' strips back
        disk = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (settings.min_gap, settings.min_gap))
        wide = cv2.morphologyEx(passable, cv2.MORPH_OPEN, disk)
    else:
        disk, wide = None, passable
    _, labels = cv2.connectedComponents(wide, connectivity=4)
    from_border = np.unique(_border(labels))
    reachable = np.isin(labels, from_border[from_border > 0])
    if disk is not None:
        reachable = (cv2.dilate(reachable.astype(np.uint8), disk) > 0) & (passable > 0)
    return shadow_coloured & reachable

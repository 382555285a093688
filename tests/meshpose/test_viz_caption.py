"""The overlay's caption: one string, sized to the image, white on a black outline that lines up with it."""

from __future__ import annotations

import numpy as np
import pytest

from meshpose.viz import draw_caption

TEXT = "az 200 el 8 th -1 score 0.882"


def _extent(mask: np.ndarray) -> tuple[int, int, int, int]:
    rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
    return int(rows[0]), int(rows[-1]), int(cols[0]), int(cols[-1])


@pytest.mark.parametrize("shape", [(256, 256), (375, 1242), (64, 300), (3000, 4000)])
def test_the_caption_fits_the_image_and_its_outline_encloses_the_text(shape):
    image = np.full((*shape, 3), 128, np.uint8)
    out = draw_caption(image, TEXT)
    white, black = (out > 230).all(-1), (out < 25).all(-1)
    assert white.any() and black.any()
    t0, t1, l0, l1 = _extent(white)
    b0, b1, k0, k1 = _extent(black)
    # the outline surrounds the text on every side (a thick copy under a thin one would stick out instead)
    assert b0 < t0 and b1 > t1 and k0 < l0 and k1 > l1
    assert k1 < shape[1] and b1 < shape[0] // 3
    height = t1 - t0
    assert height >= min(8, 0.05 * min(shape)) * 0.8     # legible: capitals at least ~5 % of the short side


def test_the_caption_does_not_touch_the_input():
    image = np.zeros((100, 200, 3), np.uint8)
    draw_caption(image, TEXT)
    assert not image.any()

"""Ground shadows: a soft shadow on a plain backdrop leaves the threshold mask, a grey object does not."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from meshpose.backends.segment import ThresholdSegmenter
from meshpose.backends.shadow import ShadowSettings, backdrop_colour, ground_shadow

BACKDROP = 250.0
OBJECT_BOX = (60, 40, 140, 90)  # x0, y0, x1, y1


def studio_photo(paint=(190, 192, 196), shadow=0.45, blur=5.0, noise=2.0, seed=0):
    """(H, W, 3) uint8 studio shot: a flat box of ``paint`` on a plain backdrop with a soft shadow cast below and
    to the right of it (opacity ``shadow``, Gaussian σ ``blur`` px), plus the object's (H, W) bool mask and the
    shadow's (H, W) bool mask (its opacity above 0.1, outside the object)."""
    h, w = 160, 200
    x0, y0, x1, y1 = OBJECT_BOX
    caster = np.zeros((h, w), np.float32)
    caster[y1 - 15:y1 + 25, x0 + 10:x1 + 40] = 1.0  # the shadow on the ground, offset by the light
    shade = cv2.GaussianBlur(caster, (0, 0), blur)
    image = np.full((h, w, 3), BACKDROP, np.float32) * (1.0 - shadow * shade[..., None])
    obj = np.zeros((h, w), bool)
    obj[y0:y1, x0:x1] = True
    image[obj] = paint
    image += np.random.default_rng(seed).normal(0.0, noise, image.shape)
    return np.clip(np.round(image), 0, 255).astype(np.uint8), obj, (shade > 0.1) & ~obj


def iou(a, b):
    return (a & b).sum() / max((a | b).sum(), 1)


@pytest.mark.parametrize("paint", [(190, 192, 196), (40, 70, 160), (76, 76, 80)], ids=["silver", "blue", "grey"])
def test_the_shadow_leaves_the_mask_the_object_stays(paint):
    image, obj, shadow = studio_photo(paint)
    plain = ThresholdSegmenter(shadow=None)(image).mask
    assert (plain & shadow).sum() > 0.5 * shadow.sum()  # a plain threshold takes the shadow for object
    found = ground_shadow(image, plain)
    assert (found & obj).sum() == 0
    assert (found & shadow).sum() > 0.8 * (plain & shadow).sum()
    mask = ThresholdSegmenter()(image).mask
    assert iou(mask, obj) > 0.9 > iou(plain, obj)


def test_a_grey_object_passes_the_colour_test_but_its_outline_keeps_it():
    """Silver paint is the backdrop's colour at a lower brightness, like a shadow; only the edge keeps it."""
    image, obj, _ = studio_photo(paint=(190, 190, 190), shadow=0.0)
    colour, _ = backdrop_colour(image)
    pixels = image[obj].astype(np.float32) / 255.0
    alpha = pixels @ colour / (colour @ colour)
    chroma = np.linalg.norm(pixels - alpha[:, None] * colour, axis=1) / (alpha * np.linalg.norm(colour))
    lo, hi = ShadowSettings().brightness
    assert np.mean((alpha > lo) & (alpha < hi) & (chroma < ShadowSettings().max_chroma)) > 0.9
    assert not ground_shadow(image, ThresholdSegmenter(shadow=None)(image).mask).any()
    no_edges = ShadowSettings(canny=(10_000, 10_000))  # without the edge test the colour test alone cuts it
    assert ground_shadow(image, obj, no_edges)[obj].mean() > 0.9


def test_nothing_is_shadow_when_the_backdrop_is_not_plain():
    """A two-tone backdrop (a grey wall beside white): the border's median is no backdrop colour, and the grey
    half, which would pass the colour test against white, must not be called shadow."""
    image, obj, _ = studio_photo(shadow=0.0)
    image[:, 100:] = np.where(obj[:, 100:, None], image[:, 100:], 150)
    _, spread = backdrop_colour(image)
    assert spread > ShadowSettings().max_backdrop_spread
    assert not ground_shadow(image, np.ones(obj.shape, bool)).any()


def test_the_worlds_studio_photos_lose_their_shadows_and_keep_their_cars():
    """On the synthetic world's own studio photos (Blinn-Phong, cast shadow, noise, JPEG; every paint of the
    palette drawn across the seeds), the mask without the shadow is far closer to the car's true silhouette."""
    from meshpose.synth.photo import render_photo
    from meshpose.synth.scene import SceneCamera
    from meshpose.synth.shapes import make_shape

    camera = SceneCamera()
    plain, shadow_free = [], []
    for seed in range(8):
        rng = np.random.default_rng(seed)
        car = make_shape("car", seed)
        image, truth, _ = render_photo(car, rng.uniform(0, 2 * np.pi), np.radians(rng.uniform(0, 30)), 0.0, camera,
                                       "white", rng, (128.0, 128.0))
        plain.append(iou(ThresholdSegmenter(shadow=None)(image).mask, truth))
        shadow_free.append(iou(ThresholdSegmenter()(image).mask, truth))
    assert np.mean(shadow_free) > 0.85 and min(shadow_free) > 0.6
    assert np.mean(shadow_free) > np.mean(plain) + 0.15

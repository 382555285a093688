"""In-plane rotation augmentation: the image rotation and the composed pose R' = Rz(φ)·R agree."""

import math

import cv2
import numpy as np
import pytest
import torch

from meshpose.geometry.pose import pascal_pose_to_rotmat
from meshpose.model.augment import (
    augment_views,
    color_jitter,
    compose_inplane_rotation,
    darkened_paint,
    images_to_tensor,
    random_paint_ratios,
    random_zooms,
    resize_images,
    rotate_images,
    rotate_masks,
    rotate_pixels,
    zoomed_uv,
)
from meshpose.model.camera import VirtualCamera
from meshpose.model.neural_mesh import make_icosphere

S = 64


def poses(n=3, seed=0):
    rng = np.random.default_rng(seed)
    R = pascal_pose_to_rotmat(rng.uniform(0, 6, n), rng.uniform(-0.5, 0.8, n), rng.uniform(-0.3, 0.3, n))
    return torch.tensor(R, dtype=torch.float32)


def test_composed_pose_projects_to_rotated_pixels():
    cam = VirtualCamera(S)
    vertices = torch.tensor(make_icosphere(2, 0.55)[0])
    R = poses()
    angles = torch.tensor([0.3, -0.7, 2.0])
    uv, depth = cam.project(vertices, R)
    uv_rot, depth_rot = cam.project(vertices, compose_inplane_rotation(R, angles))
    torch.testing.assert_close(uv_rot, rotate_pixels(uv, angles, S), atol=1e-3, rtol=0)
    torch.testing.assert_close(depth_rot, depth)  # a roll about the optical axis keeps every depth
    # Positive φ is counter-clockwise on screen (v down): a point to the right of the centre moves up.
    right = torch.tensor([[[S / 2 + 10.0, S / 2]]])
    moved = rotate_pixels(right, torch.tensor([math.pi / 2]), S)
    torch.testing.assert_close(moved, torch.tensor([[[S / 2, S / 2 - 10.0]]]), atol=1e-5, rtol=0)
    # ... and in the PASCAL convention it adds φ to θ.
    R0 = torch.tensor(pascal_pose_to_rotmat(1.0, 0.2, 0.1), dtype=torch.float32)[None]
    torch.testing.assert_close(compose_inplane_rotation(R0, torch.tensor([0.25])),
                               torch.tensor(pascal_pose_to_rotmat(1.0, 0.2, 0.35), dtype=torch.float32)[None])


def test_rotated_image_equals_rendering_at_composed_pose(colored_sphere_painter):
    R = poses(2, seed=3)
    angles = torch.tensor([0.5, -0.9])
    original = images_to_tensor(colored_sphere_painter(R.numpy(), S))
    # augment_views is what the trainer calls: the image rotation and the label must move together.
    rotated, R_aug = augment_views(original, R, angles)
    torch.testing.assert_close(R_aug, compose_inplane_rotation(R, angles))
    right = images_to_tensor(colored_sphere_painter(R_aug.numpy(), S))
    wrong = images_to_tensor(colored_sphere_painter(compose_inplane_rotation(R, -angles).numpy(), S))
    err_right = (rotated - right).abs().mean().item()
    err_wrong = (rotated - wrong).abs().mean().item()
    assert err_right < 0.04 and err_wrong > 3 * err_right
    same, R_same = augment_views(original, R, torch.zeros(2))
    assert torch.equal(same, original) and torch.equal(R_same, R)


def test_dot_lands_where_the_pixel_formula_says():
    img = torch.ones(1, 3, S, S)
    img[0, :, 10:12, 44:46] = 0.0  # a 2×2 black dot centred at pixel (u, v) = (45, 11)
    angle = torch.tensor([0.6])
    out = rotate_images(img, angle)
    weight = (1.0 - out[0, 0]).clamp(min=0)
    vv, uu = torch.meshgrid(torch.arange(S) + 0.5, torch.arange(S) + 0.5, indexing="ij")
    centroid = torch.stack([(weight * uu).sum(), (weight * vv).sum()]) / weight.sum()
    expected = rotate_pixels(torch.tensor([[[45.0, 11.0]]]), angle, S)[0, 0]
    torch.testing.assert_close(centroid, expected, atol=0.15, rtol=0)
    assert torch.allclose(out[0, :, 0, 0], torch.ones(3))  # the uncovered corner is white


def test_a_zoomed_view_moves_its_dot_where_zoomed_uv_moves_the_label():
    img = torch.ones(2, 3, S, S)
    img[:, :, 10:12, 44:46] = 0.0  # a 2×2 black dot centred at pixel (u, v) = (45, 11)
    angles, zooms = torch.tensor([0.0, 0.4]), torch.tensor([1.15, 0.9])
    out, R = augment_views(img, poses(2), angles, zooms=zooms)
    weight = (1.0 - out[:, 0]).clamp(min=0)
    vv, uu = torch.meshgrid(torch.arange(S) + 0.5, torch.arange(S) + 0.5, indexing="ij")
    centroid = torch.stack([(weight * uu).sum((1, 2)), (weight * vv).sum((1, 2))], -1) / weight.sum((1, 2))[:, None]
    label = zoomed_uv(rotate_pixels(torch.tensor([[[45.0, 11.0]]] * 2), angles, S), zooms, (S / 2, S / 2))[:, 0]
    torch.testing.assert_close(centroid, label, atol=0.2, rtol=0)
    torch.testing.assert_close(R, compose_inplane_rotation(poses(2), angles))  # a zoom leaves the rotation
    assert zoomed_uv(label, None, (S / 2, S / 2)) is label


def test_random_zooms_stay_in_their_log_symmetric_range():
    z = random_zooms(2000, 0.2, torch.Generator().manual_seed(0))
    assert float(z.min()) >= 1 / 1.2 - 1e-6 and float(z.max()) <= 1.2 + 1e-6
    assert abs(float(torch.log(z).mean())) < 0.01 and float(z.max()) > 1.18 and float(z.min()) < 1 / 1.18
    assert random_zooms(5, 0.0) is None


def toy_car(paint=(0.9, 0.9, 0.88)):
    """(1, 3, S, S) a light body on white with a dark window inside it, and its (1, S, S) mask."""
    image = torch.ones(1, 3, S, S)
    image[0, :, 20:44, 10:54] = torch.tensor(paint)[:, None, None]
    image[0, :, 24:30, 20:30] = torch.tensor([0.13, 0.16, 0.20])[:, None, None]  # glass
    mask = torch.zeros(1, S, S)
    mask[0, 20:44, 10:54] = 1.0
    return image, mask


def test_darkened_paint_scales_the_paint_and_keeps_glass_and_background():
    image, mask = toy_car()
    out = darkened_paint(image, mask, torch.tensor([0.1]))
    np.testing.assert_allclose(out[0, :, 35, 30].numpy(), [0.09, 0.09, 0.088], atol=1e-6)  # paint × 0.1
    np.testing.assert_allclose(out[0, :, 26, 25].numpy(), [0.13, 0.16, 0.20], atol=1e-6)  # glass kept
    assert torch.equal(out[0, :, 5, 5], torch.ones(3))  # background kept
    assert torch.equal(darkened_paint(image, mask, torch.tensor([1.0])), image)
    assert darkened_paint(image, mask, None) is image
    # An already dark car: its paint is its median too, so it is darkened, and nothing outside the mask moves.
    dark, _ = toy_car(paint=(0.08, 0.08, 0.09))
    out = darkened_paint(dark, mask, torch.tensor([0.5]))
    assert float(out[0, 0, 35, 30]) == pytest.approx(0.04) and torch.equal(out[0, :, 5, 5], torch.ones(3))


def test_augment_views_darkens_before_it_rotates():
    image, mask = toy_car()
    R = poses(1)
    with pytest.raises(ValueError, match="need alpha"):
        augment_views(image, R, torch.zeros(1), paint_ratios=torch.tensor([0.1]))
    out, _ = augment_views(image, R, torch.tensor([math.pi / 2]), alpha=mask, paint_ratios=torch.tensor([0.1]))
    expected = rotate_images(darkened_paint(image, mask, torch.tensor([0.1])), torch.tensor([math.pi / 2]))
    torch.testing.assert_close(out, expected)


def test_random_paint_ratios_darken_a_share_of_views_within_range():
    r = random_paint_ratios(4000, 0.5, torch.Generator().manual_seed(0))
    darkened = r < 1.0
    assert abs(float(darkened.float().mean()) - 0.5) < 0.03
    assert float(r.min()) >= 0.1 - 1e-6 and float(r[darkened].min()) < 0.11 and float(r.max()) <= 1.0
    assert abs(float(torch.log(r[darkened]).mean()) - math.log(0.1) / 2) < 0.05  # log-uniform
    gen = torch.Generator().manual_seed(0)
    assert random_paint_ratios(5, 0.0, gen) is None
    assert torch.equal(gen.get_state(), torch.Generator().manual_seed(0).get_state())  # nothing drawn when off


def test_matches_opencv_rotation_convention():
    rng = np.random.default_rng(0)
    image = cv2.GaussianBlur(rng.uniform(0, 1, (S, S, 3)).astype(np.float32), (0, 0), 2.0)
    deg = 20.0
    # cv2 puts pixel centres on integers, so the image centre S/2 of our convention is (S − 1)/2 there.
    M = cv2.getRotationMatrix2D(((S - 1) / 2, (S - 1) / 2), deg, 1.0)
    ref = cv2.warpAffine(image, M, (S, S), flags=cv2.INTER_LINEAR, borderValue=(1.0, 1.0, 1.0))
    ours = rotate_images(torch.tensor(image).permute(2, 0, 1)[None], torch.tensor([math.radians(deg)]))
    ours = ours[0].permute(1, 2, 0).numpy()
    inner = slice(12, S - 12)
    np.testing.assert_allclose(ours[inner, inner], ref[inner, inner], atol=2e-3)


def test_masks_rotate_with_images_and_jitter_keeps_range():
    mask = torch.zeros(1, S, S, dtype=torch.bool)
    mask[0, 30:34, 50:54] = True
    out = rotate_masks(mask, torch.tensor([math.pi / 2]))
    rows, cols = out[0].nonzero(as_tuple=True)
    # 90° counter-clockwise: the patch right of centre moves above it.
    assert rows.float().mean() < 16 and abs(cols.float().mean().item() + 0.5 - S / 2) < 1.0
    x = torch.rand(4, 3, 8, 8)
    y = color_jitter(x, 0.3, torch.Generator().manual_seed(0))
    assert y.min() >= 0 and y.max() <= 1 and not torch.equal(x, y)
    assert color_jitter(x, 0.0) is x


def test_resize_images():
    images = np.random.default_rng(0).integers(0, 255, (2, 100, 100, 3)).astype(np.uint8)
    assert resize_images(images, 64).shape == (2, 64, 64, 3)
    assert resize_images(images, 100) is images
    with pytest.raises(ValueError):
        resize_images(images[..., 0], 64)

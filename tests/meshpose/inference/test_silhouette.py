"""The search's silhouette term: a car's hull carved from its exact views covers each view's mask best at the view's
own pose; the splat is the projection, cell by cell; the rescoring adds weight × agreement and reorders, and leaves
the hypotheses alone without weight, hulls or mask; the mask warp follows the crop transform."""

import numpy as np
import pytest

from meshpose.backends.crop import CropTransform, centred_crop, centred_transform, warp_mask
from meshpose.geometry.pose import project_points, rot_x
from meshpose.geometry.views import paper_view_grid_deg
from meshpose.inference.search import PoseHypothesis
from meshpose.inference.silhouette import (
    hull_silhouettes,
    mask_cells,
    rescored_by_silhouette,
    silhouette_agreement,
)
from meshpose.model.alignment import flip_about_up
from meshpose.model.camera import VirtualCamera
from meshpose.model.orbit_calibration import orbit_rotations, view_silhouettes
from meshpose.model.visual_hull import hull_points
from meshpose.synth.emulator import EmulatorNoise, emulate_views
from meshpose.synth.shapes import make_shape

CAMERA = VirtualCamera(image_size=64)
DELTAS = paper_view_grid_deg(42)
TURN = flip_about_up(np.eye(3))


@pytest.fixture(scope="module")
def car():
    """(hull (P, 3) in the instance frame, view masks (42, 64, 64) bool, view rotations (42, 3, 3)) of a car's exact
    view set from 20° elevation."""
    views = emulate_views(make_shape("car", 7), np.radians([30.0, 20.0, 0.0]), DELTAS, CAMERA.image_size,
                          CAMERA.focal_px, CAMERA.distance, EmulatorNoise.exact(), np.random.default_rng(0))
    R = orbit_rotations(DELTAS, 20.0, 0.0).numpy().astype(np.float64)
    masks = view_silhouettes(views.images)
    return hull_points(masks, R, CAMERA.image_size, CAMERA.focal_px, CAMERA.distance), masks, R


def test_a_views_own_pose_agrees_best_with_its_mask(car):
    hull, masks, R = car
    right = np.array([silhouette_agreement([hull], R[j], masks[j], CAMERA)[0] for j in range(len(R))])
    turned = np.array([silhouette_agreement([hull], R[j] @ TURN, masks[j], CAMERA)[0] for j in range(len(R))])
    tilted = np.array([silhouette_agreement([hull], rot_x(np.radians(30.0)) @ R[j], masks[j], CAMERA)[0]
                       for j in range(len(R))])
    assert right.mean() > 0.85
    assert right.mean() > turned.mean() + 0.05 and right.mean() > tilted.mean() + 0.1
    assert np.mean(right > turned) > 0.7


def test_the_splat_marks_the_cells_the_points_project_into():
    rng = np.random.default_rng(1)
    points = rng.uniform(-0.5, 0.5, (200, 3))
    R = np.stack([np.eye(3), rot_x(0.7)])
    sil = hull_silhouettes(points, R, CAMERA, cells=16)
    S = CAMERA.image_size
    for n in range(2):
        uv, _ = project_points(points, R[n], np.array([0.0, 0.0, -CAMERA.distance]), CAMERA.focal_px, (S / 2, S / 2))
        want = np.zeros((16, 16), bool)
        for u, v in uv:
            if 0 <= u < S and 0 <= v < S:
                want[int(v * 16 // S), int(u * 16 // S)] = True
        np.testing.assert_array_equal(sil[n], want)


def test_mask_cells_keep_the_cells_more_than_half_covered():
    mask = np.zeros((64, 64), bool)
    mask[:, :40] = True   # columns 0..39: cells of 4 px, cell 9 covers 36..39 fully, cell 10 not at all
    cells = mask_cells(mask, 16)
    assert cells[:, :10].all() and not cells[:, 10:].any()


def _hypothesis(R, score):
    return PoseHypothesis(np.asarray(R, np.float64), 0.0, 0.0, 0.0, float(score))


def test_rescoring_adds_weight_times_agreement_and_reorders(car):
    hull, masks, R = car
    j = 5
    wrong, right = _hypothesis(R[j] @ TURN, 0.51), _hypothesis(R[j], 0.50)
    out = rescored_by_silhouette([wrong, right], [hull], masks[j], CAMERA, weight=2.0)
    a = silhouette_agreement([hull], np.stack([R[j] @ TURN, R[j]]), masks[j], CAMERA)
    assert a[1] > a[0] + 0.01
    np.testing.assert_allclose(out[0].rotation, R[j])
    assert out[0].score == pytest.approx(0.50 + 2.0 * a[1]) and out[1].score == pytest.approx(0.51 + 2.0 * a[0])


@pytest.mark.parametrize("weight, hulls, mask", [(0.0, "hull", "mask"), (2.0, None, "mask"), (2.0, "hull", None),
                                                  (2.0, "hull", "empty")])
def test_rescoring_is_off_without_weight_hulls_or_mask(car, weight, hulls, mask):
    hull, masks, R = car
    hyps = [_hypothesis(R[0] @ TURN, 0.51), _hypothesis(R[0], 0.50)]
    m = {"mask": masks[0], "empty": np.zeros_like(masks[0]), None: None}[mask]
    assert rescored_by_silhouette(hyps, [hull] if hulls else None, m, CAMERA, weight) is hyps


def test_a_mask_warped_by_a_crop_transform_lands_where_the_crop_puts_its_pixels():
    image = np.full((90, 120, 3), 255, np.uint8)
    mask = np.zeros((90, 120), bool)
    mask[30:50, 60:100] = True
    image[mask] = 0
    crop, transform = centred_crop(image, (80.0, 40.0), 1.5, 64, blur_below=0.0)
    assert transform == centred_transform((80.0, 40.0), 1.5, 64)
    warped = warp_mask(mask, transform, 64)
    dark = crop.mean(-1) < 128
    assert (warped == dark).mean() > 0.98 and warped.sum() > 0.9 * dark.sum()
    # composing: crop → original → another crop equals mapping the original straight into that crop
    other = centred_transform((70.0, 45.0), 0.8, 48)
    via = warp_mask(warped, transform.inverse().then(other), 48)
    direct = warp_mask(mask, other, 48)
    assert (via == direct).mean() > 0.97


def test_transform_composition_and_inverse():
    a, b = CropTransform(2.0, 3.0, -1.0), CropTransform(0.5, 1.0, 4.0)
    uv = np.array([[10.0, 20.0], [-3.0, 7.5]])
    np.testing.assert_allclose(a.then(b).apply(uv), b.apply(a.apply(uv)))
    np.testing.assert_allclose(a.inverse().apply(a.apply(uv)), uv)

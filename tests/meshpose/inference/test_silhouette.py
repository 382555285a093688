"""The search's silhouette term: a car's hull carved from its exact views covers each view's mask best at the view's
own pose; the splat is the projection, cell by cell, for one hull or several at once; the rescoring adds weight ×
agreement and reorders, and leaves the hypotheses alone without weight, hulls or mask; the refinement climbs the
same sum back to a view's pose from 10° away, never lowers it, and is off with the rescoring; the mask warp
follows the crop transform."""

import numpy as np
import pytest

from meshpose.backends.crop import CropTransform, centred_crop, centred_transform, warp_mask
from meshpose.geometry.pose import geodesic_distance, pascal_pose_to_rotmat, project_points, rot_x
from meshpose.geometry.views import paper_view_grid_deg
from meshpose.inference.refine import exp_so3
from meshpose.inference.search import PoseHypothesis
from meshpose.inference.silhouette import (
    hull_box,
    hull_silhouettes,
    mask_cells,
    refined_by_silhouette,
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


def test_several_hulls_at_once_agree_as_each_hull_alone(car):
    """silhouette_agreement projects every hull in one product: the mean of each hull's own IoU (its splat from
    project_points, as the test above checks it), empty hulls left out."""
    hull, masks, R = car
    rng = np.random.default_rng(2)
    hulls = [hull, hull[rng.random(len(hull)) < 0.3] * 0.9, np.zeros((0, 3)), hull + [0.05, 0.0, 0.0]]
    poses = np.stack([R[3], R[9] @ TURN, rot_x(0.4) @ R[20]])
    target = mask_cells(masks[3])
    each = []
    for points in hulls[:2] + hulls[3:]:
        sil = hull_silhouettes(points, poses, CAMERA)
        each.append((sil & target).sum((1, 2)) / (sil | target).sum((1, 2)))
    np.testing.assert_allclose(silhouette_agreement(hulls, poses, masks[3], CAMERA), np.mean(each, 0))
    assert silhouette_agreement([np.zeros((0, 3))], poses, masks[3], CAMERA).tolist() == [0.0, 0.0, 0.0]


def test_the_hull_box_is_the_median_hulls_projected_extent():
    camera = VirtualCamera(image_size=64, focal_px=80.0, distance=4.0)
    corners = np.array([[x, y, z] for x in (-0.2, 0.2) for y in (-0.5, 0.5) for z in (-0.1, 0.1)])
    hulls = [corners * k for k in (1.0, 3.0, 2.0)] + [np.zeros((0, 3))]
    near = 4.0 - 0.2  # the median hull's corners nearest the camera (z = +0.2 at identity) are the outermost
    expected = (32 - 80 * 0.4 / near, 32 - 80 * 1.0 / near, 32 + 80 * 0.4 / near, 32 + 80 * 1.0 / near)
    np.testing.assert_allclose(hull_box(hulls, np.eye(3), camera), expected)
    turned = hull_box(hulls, rot_x(np.pi / 2), camera)  # a quarter turn about x: the length (±1.0) is depth now
    np.testing.assert_allclose(turned[2] - turned[0], 2 * 80 * 0.4 / (4.0 - 1.0))
    assert turned[3] - turned[1] < 0.5 * (expected[3] - expected[1])
    assert hull_box([np.zeros((0, 3))], np.eye(3), camera) is None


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


def test_the_refinement_climbs_the_silhouette_back_to_the_views_pose(car):
    """Features that say nothing (a flat score): the hulls' outline against the view's mask alone pulls each of
    two hypotheses 10° off the view's pose back within a few degrees (where both land on it, the lower one is
    dropped: they stay 10° apart); the score is the sum at the refined pose."""
    hull, masks, R = car
    flat = lambda rotations: np.zeros(len(rotations))  # noqa: E731
    errors_after = []
    for j in (4, 17, 30):
        starts = [exp_so3(np.radians(10.0) * axis) @ R[j] for axis in (np.array([0.6, 0.8, 0.0]),
                                                                     np.array([0.0, 0.6, -0.8]))]
        out = refined_by_silhouette([_hypothesis(r, 0.0) for r in starts], flat, [hull], masks[j], CAMERA,
                                    weight=4.0, iterations=12)
        assert 1 <= len(out) <= 2 and out[0].score >= out[-1].score
        if len(out) == 2:
            assert np.degrees(geodesic_distance(out[0].rotation, out[1].rotation)) >= 10.0
        for h in out:
            assert h.score == pytest.approx(4.0 * silhouette_agreement([hull], h.rotation, masks[j], CAMERA)[0])
            np.testing.assert_allclose(pascal_pose_to_rotmat(h.azimuth, h.elevation, h.theta), h.rotation,
                                       atol=1e-9)
            errors_after.append(np.degrees(geodesic_distance(h.rotation, R[j])))
    assert np.mean(errors_after) < 5.0 and max(errors_after) < 8.0


def test_the_refinement_never_lowers_the_sum(car):
    """From wherever it starts (here a flipped hypothesis), with features that do say something, the refined
    score is at least the start's features + weight × agreement."""
    hull, masks, R = car
    rng = np.random.default_rng(3)
    V = rng.normal(size=(50, 3))
    features = lambda rotations: np.einsum("nij,kj->nki", np.asarray(rotations), V)[..., 2].mean(1)  # noqa: E731
    start = _hypothesis(R[8] @ TURN, 0.0)
    before = features(start.rotation[None])[0] + 2.0 * silhouette_agreement([hull], start.rotation, masks[8],
                                                                              CAMERA)[0]
    out = refined_by_silhouette([start], features, [hull], masks[8], CAMERA, weight=2.0, iterations=3)
    assert out[0].score >= before - 1e-12
    assert out[0].score == pytest.approx(features(out[0].rotation[None])[0] + 2.0 * silhouette_agreement(
        [hull], out[0].rotation, masks[8], CAMERA)[0])


@pytest.mark.parametrize("iterations, weight, hulls, mask", [(0, 2.0, "hull", "mask"), (3, 0.0, "hull", "mask"),
                                                             (3, 2.0, None, "mask"), (3, 2.0, "hull", None),
                                                             (3, 2.0, "hull", "empty")])
def test_the_refinement_is_off_without_iterations_weight_hulls_or_mask(car, iterations, weight, hulls, mask):
    hull, masks, R = car
    hyps = [_hypothesis(R[0] @ TURN, 0.51), _hypothesis(R[0], 0.50)]
    m = {"mask": masks[0], "empty": np.zeros_like(masks[0]), None: None}[mask]
    assert refined_by_silhouette(hyps, lambda r: np.zeros(len(r)), [hull] if hulls else None, m, CAMERA, weight,
                                 iterations) is hyps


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

"""Front/back labelling from carved visual hulls (merge.hull_alignment): the hulls of car view sets, aligned the way
the feature alignment folds them (every instance whose input camera is > 90° from the anchor's turned 180° about
up, with a few degrees of tilt), are turned back exactly; and the pieces: chamfer distance, pairwise costs,
instances left out."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from meshpose.geometry.pose import geodesic_distance, pascal_pose_to_rotmat
from meshpose.geometry.views import paper_view_grid_deg
from meshpose.model.alignment import flip_about_up
from meshpose.model.camera import VirtualCamera
from meshpose.model.hull_alignment import (
    chamfer_distance,
    front_back_asymmetry,
    hull_aligned,
    hull_flip_labels,
    hulls_tell_front_from_back,
    pair_flip_costs,
    registered_rotations,
)
from meshpose.model.orbit_calibration import orbit_rotations, view_silhouettes
from meshpose.model.visual_hull import hull_points
from meshpose.synth.emulator import EmulatorNoise, emulate_views
from meshpose.synth.shapes import make_shape

CAMERA = VirtualCamera(image_size=64)
DELTAS = paper_view_grid_deg(42)
TURN = flip_about_up(np.eye(3))


def _car_hull(seed: int, azimuth_deg: float, elevation_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """(hull points (P, 3) in the instance frame, R_instance_from_object (3, 3)) of a car's exact view set."""
    pose = np.radians([azimuth_deg, elevation_deg, 0.0])
    views = emulate_views(make_shape("car", seed), pose, DELTAS, CAMERA.image_size, CAMERA.focal_px,
                          CAMERA.distance, EmulatorNoise.exact(), np.random.default_rng(seed))
    R_views = orbit_rotations(DELTAS, elevation_deg, 0.0).numpy()       # instance frame → camera
    points = hull_points(view_silhouettes(views.images), R_views, CAMERA.image_size, CAMERA.focal_px,
                         CAMERA.distance)
    R_instance_from_object = R_views[0].T @ pascal_pose_to_rotmat(*pose)
    return points, R_instance_from_object


@pytest.fixture(scope="module")
def folded_cars():
    """Six cars, input cameras all around; alignments into the anchor's (car 0's) frame folded as the feature
    alignment folds them, each tilted by about 15° (the merge's alignments in the hard world: up to 29°).
    Returns (points in the anchor frame, which were folded (6,) bool, each alignment's tilt (6, 3, 3))."""
    azimuths = [10.0, 60.0, 140.0, 200.0, 250.0, 320.0]
    hulls = [_car_hull(30 + i, az, el) for i, (az, el) in enumerate(zip(azimuths, [20, 5, 30, 10, 25, 0], strict=True))]
    R_anchor_from_object = hulls[0][1]
    tilts = Rotation.from_rotvec(np.radians(15.0) * np.random.default_rng(0).normal(size=(6, 3)) / np.sqrt(3))
    points, folded, errors = [], [], []
    for i, ((P, R_instance_from_object), az) in enumerate(zip(hulls, azimuths, strict=True)):
        R = R_anchor_from_object @ R_instance_from_object.T
        far = abs((az - azimuths[0] + 180.0) % 360.0 - 180.0) > 90.0
        R = tilts[i].as_matrix() @ (TURN @ R if far else R) if i else R
        points.append(P @ R.T)
        folded.append(far)
        errors.append(tilts[i].as_matrix() if i else np.eye(3))
    return points, np.array(folded), np.array(errors)


def test_folded_alignments_are_turned_back_exactly(folded_cars):
    points, folded, _ = folded_cars
    assert 0 < folded.sum() < len(folded) - 1          # both kinds present, the anchor not folded
    flips, costs = hull_flip_labels(points, anchor=0)
    np.testing.assert_array_equal(flips, folded)
    assert costs.shape == (6, 6, 2) and np.isnan(costs[np.arange(6), np.arange(6)]).all()


def test_the_anchor_keeps_its_frame_whichever_index_it_has(folded_cars):
    points, folded, _ = folded_cars
    flips, _ = hull_flip_labels(points, anchor=3)     # car 3 is folded: relative to it, the others are turned
    assert not flips[3]
    np.testing.assert_array_equal(flips, folded != folded[3])


def test_an_empty_hull_is_left_out_and_never_flipped(folded_cars):
    points, folded, _ = folded_cars
    points = list(points)
    points[2] = np.zeros((0, 3))
    flips, costs = hull_flip_labels(points, anchor=0)
    assert not flips[2] and np.isnan(costs[2]).all()
    keep = np.arange(6) != 2
    np.testing.assert_array_equal(flips[keep], folded[keep])
    assert not hull_flip_labels(points, anchor=2)[0].any()   # no anchor hull: nothing is decided


def test_registration_takes_most_of_the_tilt_out_of_the_turned_back_alignments(folded_cars):
    points, folded, tilts = folded_cars
    unfolded = [p @ TURN.T if f else p for p, f in zip(points, folded, strict=True)]
    added = registered_rotations(unfolded, anchor=0)
    np.testing.assert_array_equal(added[0], np.eye(3))
    # turning a tilted alignment back leaves the tilt conjugated by the turn: same angle, other axis
    errors = np.where(folded[:, None, None], TURN @ tilts @ TURN.T, tilts)[1:]
    before = np.degrees(geodesic_distance(np.eye(3), errors))
    after = np.degrees(geodesic_distance(np.eye(3), added[1:] @ errors))
    # measured: 5.7 15.2 12.2 22.9 8.4 degrees → 1.2 6.5 7.9 8.1 7.4 (the cars' shapes differ: a residual stays)
    assert after.max() < 10.0 < before.max() and np.median(after) < 0.7 * np.median(before)


def test_hull_aligned_turns_then_registers_the_given_alignments(folded_cars):
    points, folded, _ = folded_cars
    identity = np.tile(np.eye(3), (6, 1, 1))            # the points are in the anchor frame already
    R, turned, degrees = hull_aligned(points, identity, anchor=0)
    np.testing.assert_array_equal(turned, folded)
    np.testing.assert_allclose(R, np.where(folded[:, None, None], TURN, identity), atol=1e-12)
    assert not degrees.any()
    R2, turned2, degrees2 = hull_aligned(points, identity, anchor=0, register=True)
    np.testing.assert_array_equal(turned2, folded)
    added = registered_rotations([p @ r.T for p, r in zip(points, R, strict=True)], anchor=0)
    np.testing.assert_allclose(R2, added @ R, atol=1e-12)
    np.testing.assert_allclose(degrees2, np.degrees(geodesic_distance(np.eye(3), added)))
    assert degrees2[0] == 0 and degrees2[1:].max() > 5


def test_pair_costs_prefer_the_true_front_back_despite_a_small_tilt_and_shift():
    # the margin is a quarter of the distance (voxel-limited); larger tilts are left to the joint labelling above
    points, _ = _car_hull(40, 30.0, 15.0)
    tilt = Rotation.from_euler("xy", [5.0, -4.0], degrees=True).as_matrix()
    same = points @ tilt.T + [0.02, -0.03, 0.01]
    as_is, turned = pair_flip_costs(points, same)
    assert as_is < 0.9 * turned  # measured 0.028 against 0.035
    as_is, turned = pair_flip_costs(points, same @ TURN.T)
    assert turned < 0.9 * as_is


def _asymmetry(category: str, seed: int) -> float:
    azimuth, elevation = 40.0 * seed, 15.0
    views = emulate_views(make_shape(category, seed), np.radians([azimuth, elevation, 0.0]), DELTAS, CAMERA.image_size,
                          CAMERA.focal_px, CAMERA.distance, EmulatorNoise.exact(), np.random.default_rng(seed))
    return front_back_asymmetry(view_silhouettes(views.images), orbit_rotations(DELTAS, elevation, 0.0).numpy(),
                                CAMERA.image_size, CAMERA.focal_px, CAMERA.distance)


def test_a_bus_hull_cannot_tell_front_from_back_a_car_and_an_aeroplane_can():
    # a bus is a box (its axles sit a little off-centre); a car's cabin and an aeroplane's nose and fin are not
    # measured at 42 exact views: car 0.08–0.13, aeroplane 0.19–0.32, bus −0.001–0.017 (seeds 30–33)
    for seed in (30, 31):
        bus, car, aeroplane = (_asymmetry(c, seed) for c in ("bus", "car", "aeroplane"))
        assert abs(bus) < 0.03 < car < aeroplane, (seed, bus, car, aeroplane)


def test_the_gate_takes_the_median_of_the_measured_hulls_and_zero_always_opens_it():
    nan = float("nan")
    assert hulls_tell_front_from_back(np.array([0.07, 0.01, 0.08, nan]), 0.03)[0]   # median of the three measured
    assert not hulls_tell_front_from_back(np.array([0.07, 0.01, 0.02, nan]), 0.03)[0]
    assert not hulls_tell_front_from_back(np.array([nan, nan]), 0.03)[0]            # nothing to judge by
    assert hulls_tell_front_from_back(np.array([-0.02, -0.01]), 0.0)[0]             # 0: always act
    assert hulls_tell_front_from_back(np.array([0.07, 0.01, 0.08, nan]), 0.03)[1] == pytest.approx(0.07)
    assert np.isnan(hulls_tell_front_from_back(np.array([nan, nan]), 0.03)[1])


def test_the_asymmetry_needs_views_to_split():
    masks = np.ones((4, 8, 8), bool)
    assert np.isnan(front_back_asymmetry(masks, np.tile(np.eye(3), (4, 1, 1)), 8, 10.0, 3.0))


def test_chamfer_distance_is_zero_on_itself_and_symmetric():
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=(50, 3)), rng.normal(size=(70, 3))
    assert chamfer_distance(a, a) == 0.0
    assert chamfer_distance(a, b) == pytest.approx(chamfer_distance(b, a))
    assert chamfer_distance(a, a + [0.1, 0.0, 0.0]) == pytest.approx(0.2)


def test_the_hull_of_a_ball_contains_the_ball_and_little_more():
    # silhouettes of a ball of radius r at the centre: disks of radius f·r/√(D²−r²) (the tangent cone)
    r, S = 0.4, CAMERA.image_size
    disk = CAMERA.focal_px * r / np.sqrt(CAMERA.distance ** 2 - r ** 2)
    yy, xx = np.mgrid[:S, :S] + 0.5
    mask = (xx - S / 2) ** 2 + (yy - S / 2) ** 2 <= disk ** 2
    R = orbit_rotations(paper_view_grid_deg(12), 20.0, 0.0).numpy()
    points = hull_points(np.repeat(mask[None], len(R), 0), R, S, CAMERA.focal_px, CAMERA.distance)
    axis = np.linspace(-0.6, 0.6, 40)
    grid = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)
    voxel = axis[1] - axis[0]
    inside = grid[np.linalg.norm(grid, axis=1) <= r - voxel]
    kept = {tuple(np.round(p, 6)) for p in points}
    assert all(tuple(np.round(p, 6)) in kept for p in inside)      # a visual hull contains the object
    radii = np.linalg.norm(points, axis=1)
    assert np.median(radii) <= r and radii.max() <= 1.25 * r       # views from one orbit leave the poles loose

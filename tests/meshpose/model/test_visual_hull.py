"""The visual hull of views that cut the object off at their border: a view carves only what its frame shows."""

import numpy as np
import pytest

from meshpose.geometry.views import paper_view_grid_deg
from meshpose.model.camera import VirtualCamera
from meshpose.model.orbit_calibration import orbit_rotations, view_silhouettes
from meshpose.model.visual_hull import hull_points
from meshpose.synth.emulator import EmulatorNoise, emulate_views
from meshpose.synth.shapes import make_shape

CAMERA = VirtualCamera(image_size=64)
DELTAS = paper_view_grid_deg(42)


def _hull_length(zoom: float) -> tuple[float, float, float]:
    """(hull's extent along the car's length, the car's length, share of views whose silhouette touches the
    border) for exact views rendered ``zoom`` × larger than the virtual camera, carved at that zoom."""
    car = make_shape("car", 3)
    focal = zoom * CAMERA.focal_px
    views = emulate_views(car, np.radians([90.0, 10.0, 0.0]), DELTAS, CAMERA.image_size, focal, CAMERA.distance,
                          EmulatorNoise.exact(), np.random.default_rng(0))
    masks = view_silhouettes(views.images)
    touching = np.mean([m[0].any() or m[-1].any() or m[:, 0].any() or m[:, -1].any() for m in masks])
    R_views = orbit_rotations(DELTAS, 10.0, 0.0).numpy()  # instance frame (the input camera's) → camera
    points = hull_points(masks, R_views, CAMERA.image_size, focal, CAMERA.distance, extent=0.7)
    R_instance_from_object = R_views[0].T @ views.true_rotations[0]
    along = points @ R_instance_from_object[:, 1]  # the car's length is its object-frame y axis
    length = np.ptp(car.vertices[:, 1])
    return float(np.ptp(along)), float(length), float(touching)


def test_views_that_cut_the_car_off_still_carve_its_whole_length():
    hull, length, touching = _hull_length(1.7)
    assert touching > 0.3                  # the frame cuts the car off in many views
    assert hull >= 0.9 * length            # yet nothing beyond a view's border is carved by it


def test_views_inside_their_frame_carve_as_before():
    hull, length, touching = _hull_length(1.0)
    assert touching == 0.0
    assert hull == pytest.approx(length, abs=0.15)

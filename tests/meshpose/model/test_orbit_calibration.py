"""Orbit calibration, the main departure from the paper: each view set's input elevation, roll and scale from its
silhouettes alone — exact views at known input cameras are recovered within 3°, noisy emulated ones within a
stated bound, and the estimate beats the paper's P_y = I."""

import numpy as np
import pytest

from meshpose.geometry.views import paper_view_grid_deg
from meshpose.model.camera import VirtualCamera
from meshpose.model.orbit_calibration import calibrate_orbit, orbit_rotations, view_silhouettes
from meshpose.synth.emulator import EmulatorNoise, emulate_views
from meshpose.synth.shapes import make_shape

CAMERA = VirtualCamera(image_size=64)
DELTAS = paper_view_grid_deg(42)  # half the paper's grid: the calibration's cost halves, its estimates hold


def _calibrate(images):
    return calibrate_orbit(view_silhouettes(images), DELTAS, CAMERA.image_size, CAMERA.focal_px, CAMERA.distance)


@pytest.mark.parametrize("e0, t0", [(25.0, 0.0), (-15.0, 5.0), (40.0, -8.0)])
def test_exact_views_at_known_input_cameras_are_recovered_within_3_degrees(e0, t0):
    views = emulate_views(make_shape("car", 11), np.radians([70.0, e0, t0]), DELTAS, 64, CAMERA.focal_px,
                          CAMERA.distance, EmulatorNoise.exact(), np.random.default_rng(0))
    c = _calibrate(views.images)
    assert abs(c.elevation_deg - e0) <= 3.0 and abs(c.theta_deg - t0) <= 3.0
    assert c.scale == pytest.approx(1.0, abs=0.15)  # the views were rendered at the virtual camera's scale
    assert c.score > c.nominal_score or abs(e0) < 1e-9


def test_scale_is_measured_from_the_silhouettes():
    views = emulate_views(make_shape("car", 12), np.radians([10.0, 20.0, 0.0]), DELTAS, 64, 1.25 * CAMERA.focal_px,
                          CAMERA.distance, EmulatorNoise.exact(), np.random.default_rng(0))
    assert _calibrate(views.images).scale == pytest.approx(1.25, rel=0.12)


def test_noisy_views_are_recovered_within_a_stated_bound():
    # the emulator's pose noise, flips and appearance defects (no orbit tilt: the truth stays the input's e₀)
    noise = EmulatorNoise(sigma_azimuth_deg=10.0, sigma_elevation_deg=5.0, janus_p=0.15)
    errors = []
    for seed, e0 in enumerate([30.0, -10.0]):
        views = emulate_views(make_shape("car", 20 + seed), np.radians([200.0, e0, 0.0]), DELTAS, 64,
                              CAMERA.focal_px, CAMERA.distance, noise, np.random.default_rng(seed))
        errors.append(abs(_calibrate(views.images).elevation_deg - e0))
    assert max(errors) <= 6.0  # measured 2.5° and 1.25° on these two sets


def test_orbit_rotations_follow_the_input_camera():
    R = orbit_rotations(np.array([[0.0, 0.0], [90.0, 10.0]]), 20.0, 5.0).numpy()
    from meshpose.geometry.pose import pascal_pose_to_rotmat

    np.testing.assert_allclose(R[0], pascal_pose_to_rotmat(0.0, np.radians(20), np.radians(5)), atol=1e-12)
    np.testing.assert_allclose(R[1], pascal_pose_to_rotmat(np.radians(90), np.radians(30), np.radians(5)),
                               atol=1e-12)

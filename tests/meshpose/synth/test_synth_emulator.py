"""Zero-1-to-3 emulator: the true orbit against LookAt composition, noise statistics, Janus flips, determinism."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from meshpose.geometry.pose import (
    geodesic_distance,
    pascal_pose_to_extrinsics,
    pascal_pose_to_rotmat,
    rotmat_to_pascal_pose,
    wrap_angle,
)
from meshpose.geometry.views import nominal_view_rotmat, object_to_instance_rotmat, paper_view_grid_deg
from meshpose.render import render_mesh
from meshpose.synth.emulator import EmulatorNoise, emulate_views, sample_view_rotations
from meshpose.synth.shapes import make_shape

SIZE, FOCAL, DIST = 64, 110.0, 3.0
DELTAS = np.array([[0, 0], [30, 0], [-60, 15], [90, 0], [180, -15], [-90, 30], [45, -30]], float)


@pytest.fixture(scope="module")
def car():
    return make_shape("car", 2)


def render_uint8(shape, R, distance=DIST):
    """Independent reference: render_mesh at world→camera rotations R (M, 3, 3), camera at ``distance`` on −z."""
    t = np.tile([0.0, 0.0, -distance], (len(R), 1))
    out = render_mesh(shape.vertices, shape.faces, R, t, FOCAL, (SIZE / 2, SIZE / 2), SIZE,
                      face_colors=shape.face_colors)
    return np.round(out.rgb.numpy() * 255).clip(0, 255).astype(np.uint8)


def nominal_composed_rotmat(input_pose, deltas_deg):
    """The paper's LookAt pose, mapped to the object frame: nominal(Δaz, Δel) · G(R_input)."""
    G = object_to_instance_rotmat(pascal_pose_to_rotmat(*input_pose))
    return nominal_view_rotmat(np.deg2rad(deltas_deg[:, 0]), np.deg2rad(deltas_deg[:, 1])) @ G


def sample_view_poses(input_pose, deltas, noise, rng):
    """(M, 3) angles (a, e, θ) of the emulator's rotations, and its Janus flags."""
    R, janus, _ = sample_view_rotations(input_pose, deltas, noise, rng)
    return np.stack(rotmat_to_pascal_pose(R), -1), janus


def emulate_exact(shape, input_pose, deltas=DELTAS, seed=0):
    return emulate_views(shape, input_pose, deltas, SIZE, FOCAL, DIST, EmulatorNoise.exact(),
                         np.random.default_rng(seed))


def test_output_types_and_shapes(car):
    views = emulate_views(car, (0.3, 0.2, 0.05), DELTAS, SIZE, FOCAL, DIST, EmulatorNoise(),
                          np.random.default_rng(0))
    assert views.images.shape == (len(DELTAS), SIZE, SIZE, 3) and views.images.dtype == np.uint8
    assert views.true_poses.shape == (len(DELTAS), 3) and views.true_poses.dtype == np.float64
    assert views.janus.shape == (len(DELTAS),) and views.janus.dtype == bool
    # white background and a centred object
    assert np.all(views.images[:, 0, 0] == 255)
    mask = np.any(views.images[0] < 250, axis=-1)
    rows, cols = np.nonzero(mask)
    assert abs(rows.mean() - SIZE / 2) < 6 and abs(cols.mean() - SIZE / 2) < 6


def test_exact_views_at_zero_elevation_are_the_lookat_views(car):
    """e₀ = 0, θ₀ = 0: the true orbit coincides with the paper's nominal LookAt pose composed with the
    instance frame, so the emulator's images are those renders (within 1 grey level)."""
    input_pose = (0.7, 0.0, 0.0)
    views = emulate_exact(car, input_pose)
    R_nominal = nominal_composed_rotmat(input_pose, DELTAS)
    expected = render_uint8(car, R_nominal)
    assert np.abs(views.images.astype(int) - expected.astype(int)).max() <= 1
    R_true = pascal_pose_to_rotmat(*views.true_poses.T)
    np.testing.assert_allclose(R_true, R_nominal, atol=1e-9)
    assert not views.janus.any()


def test_exact_views_follow_the_true_orbit_with_theta(car):
    input_pose = (1.1, np.deg2rad(25), np.deg2rad(-8))
    views = emulate_exact(car, input_pose)
    np.testing.assert_allclose(views.true_poses[:, 0], np.mod(1.1 + np.deg2rad(DELTAS[:, 0]), 2 * np.pi), atol=1e-12)
    np.testing.assert_allclose(views.true_poses[:, 1], np.deg2rad(25 + DELTAS[:, 1]), atol=1e-12)
    np.testing.assert_allclose(views.true_poses[:, 2], np.deg2rad(-8), atol=1e-12)
    R, _ = pascal_pose_to_extrinsics(*views.true_poses.T, DIST)
    assert np.abs(views.images.astype(int) - render_uint8(car, R).astype(int)).max() <= 1


def lookat_orbit_gap_rad(delta_az, e0):
    """Geodesic angle between the true orbit and the nominal LookAt view (Δel = 0, θ₀ = 0), derived by hand.

    R_in = Rx(e₀−π/2)·Rz(−a₀), G = Rx(−π/2)ᵀ·R_in = Rx(e₀)·Rz(−a₀); nominal = Rx(−π/2)·Rz(−Δ)·G;
    true = Rx(e₀−π/2)·Rz(−a₀−Δ). Then nominalᵀ·true = Rz(a₀)·[Rx(−e₀)Rz(Δ)Rx(e₀) · Rz(−Δ)]·Rz(−a₀): a rotation
    by Δ about u = Rx(−e₀)·ẑ = (0, sin e₀, cos e₀) after one by −Δ about ẑ; conjugation keeps the angle.
    """
    u = np.array([0.0, np.sin(e0), np.cos(e0)])
    gap = Rotation.from_rotvec(delta_az * u) * Rotation.from_rotvec(-delta_az * np.array([0.0, 0.0, 1.0]))
    return gap.magnitude()


def test_lookat_gap_closed_form_matches_scipy():
    # quaternion product of the two half-angle rotations: cos(gap/2) = cos²(Δ/2) + sin²(Δ/2)·cos e₀
    for e0 in np.deg2rad([5, 20, 40]):
        closed = 2 * np.arccos(np.cos(np.pi / 4) ** 2 + np.sin(np.pi / 4) ** 2 * np.cos(e0))
        assert lookat_orbit_gap_rad(np.pi / 2, e0) == pytest.approx(closed, abs=1e-12)


def test_tilted_input_true_orbit_differs_from_lookat_by_the_derived_angle(car):
    deltas = np.array([[90.0, 0.0]])
    gaps = []
    for e0_deg in (10.0, 20.0, 30.0):
        input_pose = (0.4, np.deg2rad(e0_deg), 0.0)
        views = emulate_exact(car, input_pose, deltas)
        R_true = pascal_pose_to_rotmat(*views.true_poses.T)
        R_nominal = nominal_composed_rotmat(input_pose, deltas)
        gap = float(geodesic_distance(R_true, R_nominal)[0])
        assert gap == pytest.approx(lookat_orbit_gap_rad(np.pi / 2, np.deg2rad(e0_deg)), abs=1e-6)
        gaps.append(gap)
        if e0_deg == 20.0:
            assert np.rad2deg(gap) == pytest.approx(28.2, abs=0.1)  # 2·arccos((1 + cos 20°)/2)
            # and the image is the true-orbit render, visibly not the nominal one
            R, _ = pascal_pose_to_extrinsics(*views.true_poses.T, DIST)
            assert np.abs(views.images.astype(int) - render_uint8(car, R).astype(int)).max() <= 1
            nominal_image = render_uint8(car, R_nominal)
            assert np.abs(views.images.astype(int) - nominal_image.astype(int)).mean() > 3
    assert 0 < gaps[0] < gaps[1] < gaps[2]


def test_pose_noise_statistics():
    noise = EmulatorNoise()  # σ_az 10°, σ_el 5°, Janus p 0.05 for |Δaz| ≥ 90°
    deltas = np.tile(paper_view_grid_deg(), (200, 1))  # 16,800 requested views
    a0, e0, t0 = 0.5, np.deg2rad(10), 0.1
    poses, janus = sample_view_poses((a0, e0, t0), deltas, noise, np.random.default_rng(3))
    input_view = np.all(deltas == 0, axis=1)
    eligible = np.abs(180 - np.mod(180 - deltas[:, 0], 360)) >= 90
    nominal_az = a0 + np.deg2rad(deltas[:, 0]) + np.where(janus, np.pi, 0.0)
    az_err = np.rad2deg(wrap_angle(poses[:, 0] - nominal_az))
    el_err = np.rad2deg(poses[:, 1] - (e0 + np.deg2rad(deltas[:, 1])))
    noisy = ~input_view
    assert np.std(az_err[noisy]) == pytest.approx(10.0, rel=0.2)
    assert np.std(el_err[noisy]) == pytest.approx(5.0, rel=0.2)
    assert abs(np.mean(az_err[noisy])) < 0.5 and abs(np.mean(el_err[noisy])) < 0.3
    np.testing.assert_allclose(az_err[input_view], 0, atol=1e-9)  # view (0, 0) re-renders the input
    np.testing.assert_allclose(el_err[input_view], 0, atol=1e-9)
    assert janus[eligible].mean() == pytest.approx(0.05, rel=0.2)
    assert not janus[~eligible].any()
    np.testing.assert_allclose(poses[:, 2], t0)


def test_emulate_views_uses_the_sampled_poses(car):
    noise, deltas = EmulatorNoise(janus_p=0.5), paper_view_grid_deg(24)
    views = emulate_views(car, (0.2, 0.3, 0.0), deltas, SIZE, FOCAL, DIST, noise, np.random.default_rng(11))
    R, janus, _ = sample_view_rotations((0.2, 0.3, 0.0), deltas, noise, np.random.default_rng(11))
    np.testing.assert_array_equal(views.true_rotations, R)
    np.testing.assert_array_equal(views.janus, janus)


def test_janus_flip_renders_from_the_opposite_azimuth(car):
    noise = EmulatorNoise(**{**EmulatorNoise.exact().__dict__, "janus_p": 1.0, "janus_min_abs_daz_deg": 90.0})
    deltas = np.array([[0, 0], [180, 0], [90, 0], [-90, 0], [60, 0]], float)
    flipped = emulate_views(car, (0.3, 0.0, 0.0), deltas, SIZE, FOCAL, DIST, noise, np.random.default_rng(0))
    exact = emulate_exact(car, (0.3, 0.0, 0.0), deltas)
    np.testing.assert_array_equal(flipped.janus, [False, True, True, True, False])
    np.testing.assert_array_equal(flipped.images[1], exact.images[0])  # Δaz 180° flipped = the input view
    np.testing.assert_array_equal(flipped.images[2], exact.images[3])  # +90° flipped = −90°
    np.testing.assert_array_equal(flipped.images[4], exact.images[4])  # not eligible
    np.testing.assert_allclose(flipped.true_poses[1, 0], exact.true_poses[0, 0], atol=1e-12)


def test_deterministic_per_seed_and_appearance_defects_are_mild(car):
    args = (car, (0.3, 0.2, 0.0), DELTAS, SIZE, FOCAL, DIST, EmulatorNoise())
    a, b = emulate_views(*args, np.random.default_rng(5)), emulate_views(*args, np.random.default_rng(5))
    c = emulate_views(*args, np.random.default_rng(6))
    np.testing.assert_array_equal(a.images, b.images)
    np.testing.assert_array_equal(a.true_poses, b.true_poses)
    assert not np.array_equal(a.images, c.images)
    # appearance only: same poses as exact, images differ a little, background stays white
    appearance = EmulatorNoise(sigma_azimuth_deg=0, sigma_elevation_deg=0, janus_p=0)
    d = emulate_views(car, (0.3, 0.2, 0.0), DELTAS, SIZE, FOCAL, DIST, appearance, np.random.default_rng(5))
    exact = emulate_exact(car, (0.3, 0.2, 0.0))
    np.testing.assert_array_equal(d.true_poses, exact.true_poses)
    diff = np.abs(d.images.astype(int) - exact.images.astype(int))
    assert 0.5 < diff.mean() < 10
    assert np.all(d.images[:, :3, :3] == 255)


def test_input_view_is_never_flipped():
    noise = EmulatorNoise(janus_p=1.0, janus_min_abs_daz_deg=0.0)
    poses, janus = sample_view_poses((0.3, 0.1, 0.0), np.array([[0, 0], [0, 15], [15, 0]]), noise,
                                     np.random.default_rng(0))
    np.testing.assert_array_equal(janus, [False, True, True])
    np.testing.assert_allclose(poses[0], [0.3, 0.1, 0.0], atol=1e-12)


def test_noise_knobs_validate():
    with pytest.raises(ValueError):
        EmulatorNoise(sigma_azimuth_deg=-1)
    with pytest.raises(ValueError):
        EmulatorNoise(janus_p=1.5)
    assert all(v == 0 for v in EmulatorNoise.exact().__dict__.values())

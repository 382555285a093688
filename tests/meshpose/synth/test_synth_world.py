"""The hard world's knobs, each pinned to its effect: the emulator's orbit tilt, hallucinated far side, scale and
centre drift; the photo renderer against the emulator's; the occluder levels; the appearance model's parts; the
shape augmentation."""

import numpy as np
import pytest
import trimesh

from meshpose.geometry.pose import geodesic_distance, pascal_pose_to_rotmat
from meshpose.geometry.views import paper_view_grid_deg
from meshpose.synth.appearance import GLASS, HEADLIGHTS, TAIL_LIGHT, face_geometry, paint_shape
from meshpose.synth.emulator import EmulatorNoise, emulate_views, render_views, sample_view_rotations
from meshpose.synth.photo import OCCLUSION_LEVELS, add_occluders, render_photo
from meshpose.synth.scene import SceneCamera, render_scene
from meshpose.synth.shape_augment import ShapeAugmentation, augment_shape
from meshpose.synth.shapes import Shape, make_shape
from meshpose.synth.world import WorldSettings, prior_shape, split_instances

SIZE, FOCAL, DIST = 64, 110.0, 3.0
EXACT = EmulatorNoise.exact()


@pytest.fixture(scope="module")
def car():
    return make_shape("car", 2)


def knob(**values) -> EmulatorNoise:
    return EmulatorNoise(**(EXACT.__dict__ | values))


def orbit(input_pose, deltas):
    a0, e0, t0 = input_pose
    e = np.clip(e0 + np.radians(deltas[:, 1]), -np.radians(89), np.radians(89))
    return pascal_pose_to_rotmat(a0 + np.radians(deltas[:, 0]), e, np.full(len(deltas), t0))


# --------------------------------------------------------------------------------------------- emulator
def test_zero_tilt_gives_the_true_orbit_and_a_tilt_tilts_it():
    deltas, pose = paper_view_grid_deg(84), (0.4, np.radians(20), 0.05)
    R0, _, tilt0 = sample_view_rotations(pose, deltas, EXACT, np.random.default_rng(0))
    assert tilt0 == 0.0
    np.testing.assert_allclose(R0, orbit(pose, deltas), atol=1e-12)
    R1, _, tilt = sample_view_rotations(pose, deltas, knob(orbit_tilt_sigma_deg=10.0), np.random.default_rng(1))
    err = np.degrees(geodesic_distance(R1, orbit(pose, deltas)))
    assert abs(tilt) > 1.0 and err[0] < 1e-6  # the input view stays the input
    assert err.max() > 0.5 * abs(tilt)  # the other views orbit a tilted axis
    # it is the orbit of an input camera at e₀ + ε, mapped back to the object frame
    G = pascal_pose_to_rotmat(pose[0], pose[1] + np.radians(tilt), pose[2]).T @ pascal_pose_to_rotmat(*pose)
    np.testing.assert_allclose(R1, orbit((pose[0], pose[1] + np.radians(tilt), pose[2]), deltas) @ G, atol=1e-12)


def test_hallucination_changes_far_views_only_and_off_matches_the_hidden_mesh(car):
    deltas = np.array([[0, 0], [30, 0], [150, 0], [180, 15], [-150, 0]], float)
    pose = (0.3, np.radians(10), 0.0)
    prior = prior_shape("car", 7, WorldSettings())
    off = emulate_views(car, pose, deltas, SIZE, FOCAL, DIST, EXACT, np.random.default_rng(0), prior=prior)
    truth, _ = render_views(car, off.true_rotations, SIZE, FOCAL, DIST)
    np.testing.assert_array_equal(off.images, np.round(truth * 255).clip(0, 255).astype(np.uint8))
    on = emulate_views(car, pose, deltas, SIZE, FOCAL, DIST, knob(hallucination_p=1.0,
                                                                  hallucination_min_abs_daz_deg=120.0),
                       np.random.default_rng(0), prior=prior)
    np.testing.assert_array_equal(on.hallucinated, [False, False, True, True, True])
    np.testing.assert_array_equal(on.images[:2], off.images[:2])
    for i in (2, 3, 4):
        assert np.abs(on.images[i].astype(int) - off.images[i].astype(int)).mean() > 2.0
    np.testing.assert_array_equal(on.true_rotations, off.true_rotations)  # the pose is kept, the content is not


def test_scale_and_centre_drift_move_the_object_but_not_the_input_view(car):
    deltas = np.array([[0, 0], [45, 0], [-45, 15], [90, 0]], float)
    pose = (0.3, 0.1, 0.0)
    exact = emulate_views(car, pose, deltas, SIZE, FOCAL, DIST, EXACT, np.random.default_rng(0))
    drift = emulate_views(car, pose, deltas, SIZE, FOCAL, DIST, knob(scale_drift=0.2, centre_drift=0.08),
                          np.random.default_rng(0))
    np.testing.assert_array_equal(drift.images[0], exact.images[0])

    def centre_and_size(image):
        ys, xs = np.nonzero((image < 250).any(-1))
        return np.array([xs.mean(), ys.mean()]), len(xs)

    pairs = [(centre_and_size(d), centre_and_size(e)) for d, e in zip(drift.images[1:], exact.images[1:],
                                                                      strict=True)]
    moved = [np.linalg.norm(d[0] - e[0]) for d, e in pairs]
    resized = [abs(np.log(d[1] / e[1])) for d, e in pairs]
    assert max(moved) > 1.0 and max(resized) > 0.05


# ------------------------------------------------------------------------------------------------ photos
def test_the_photo_renderer_differs_from_the_emulators_at_the_same_pose(car):
    camera = SceneCamera(image_size=SIZE, focal_px=FOCAL, distance=DIST, principal_jitter=0.0)
    centre = np.array([SIZE / 2, SIZE / 2])
    painted = split_instances([car], 1, "car", WorldSettings(), (0, 0))[0]
    flat, flat_mask = render_scene(painted, 0.5, 0.2, 0.0, camera, "white", np.random.default_rng(0),
                                   light_jitter=0.0, principal=centre)
    photo, mask, info = render_photo(painted, 0.5, 0.2, 0.0, camera, "white", np.random.default_rng(0), centre)
    np.testing.assert_array_equal(mask, flat_mask)  # the same geometry and camera …
    diff = np.abs(photo.astype(int) - flat.astype(int))
    assert diff[mask].mean() > 5.0  # … in other light: specular, ambient, colour
    assert diff[~mask].mean() > 1.0  # shadow, noise and JPEG on the background
    assert 0 < info["ambient"] < 1 and info["occluded"] == 0.0


@pytest.mark.parametrize("level", [1, 2, 3])
def test_an_occluder_level_covers_a_share_within_its_range(car, level):
    camera = SceneCamera(image_size=96, focal_px=165.0, distance=DIST, principal_jitter=0.0)
    image, mask = render_scene(car, 0.8, 0.2, 0.0, camera, "white", np.random.default_rng(0))
    lo, hi = OCCLUSION_LEVELS[level]
    occluded, covered = add_occluders(image, mask, (lo, hi), np.random.default_rng(level))
    assert lo <= covered <= hi
    changed = (occluded != image).any(-1)
    assert lo - 0.02 <= (changed & mask).sum() / mask.sum() <= hi + 0.02


# ------------------------------------------------------------------------------------------- appearance
def _box_car() -> Shape:
    """A CAD-like car made of boxes (body, cabin), no colours of its own."""
    body = trimesh.creation.box(extents=(0.44, 1.0, 0.2), transform=trimesh.transformations.translation_matrix(
        (0, 0, 0.1)))
    cabin = trimesh.creation.box(extents=(0.4, 0.5, 0.16), transform=trimesh.transformations.translation_matrix(
        (0, 0.05, 0.28)))
    mesh = trimesh.util.concatenate([body.subdivide().subdivide(), cabin.subdivide().subdivide()])
    v = np.asarray(mesh.vertices, np.float32)
    v = (v - (v.min(0) + v.max(0)) / 2) / (v.max(0) - v.min(0)).max()
    return Shape("box_car", "car", v.astype(np.float32), np.asarray(mesh.faces, np.int64),
                 np.full((len(mesh.faces), 3), 0.6, np.float32))


def test_the_appearance_model_finds_parts_from_geometry_alone():
    shape = _box_car()
    colors = paint_shape(shape.vertices, shape.faces, "car", np.random.default_rng(3), texture=0.0)
    g = face_geometry(shape.vertices, shape.faces)
    lights = (g["h"] > 0.3) & (g["h"] < 0.62) & (g["w"] > 0.45)
    front, back = lights & (g["l"] < 0.05), lights & (g["l"] > 0.95)
    assert front.any() and back.any()
    assert any(np.allclose(colors[front][0], c, atol=1e-6) for c in HEADLIGHTS)
    np.testing.assert_allclose(colors[back], np.tile(TAIL_LIGHT, (back.sum(), 1)), atol=1e-6)
    glass = (g["h"] > 0.58) & (np.abs(g["n"][:, 2]) < 0.85)
    np.testing.assert_allclose(colors[glass], np.tile(GLASS, (glass.sum(), 1)), atol=1e-6)
    # windscreen and rear window are the same glass: no designed bright/dark front/back cue
    assert (glass & (g["n"][:, 1] < -0.5)).any() and (glass & (g["n"][:, 1] > 0.5)).any()


def test_paint_comes_from_a_palette_with_white_silver_and_black():
    rng = np.random.default_rng(0)
    shape = make_shape("car", 5)
    bodies = [paint_shape(shape.vertices, shape.faces, "car", rng, texture=0.0)[0] for _ in range(300)]
    luma = np.array(bodies).mean(1)
    assert (luma > 0.85).mean() > 0.15 and (luma < 0.12).mean() > 0.1  # white and black cars are common


def test_shape_augmentation_makes_distinct_instances_in_the_object_frame(car):
    settings = ShapeAugmentation()
    a = augment_shape(car, settings, np.random.default_rng(1))
    b = augment_shape(car, settings, np.random.default_rng(2))
    for s in (a, b):
        extent = s.vertices.max(0) - s.vertices.min(0)
        assert extent[1] == pytest.approx(1.0, abs=1e-5) and extent.argmax() == 1  # the length stays along y
        np.testing.assert_allclose((s.vertices.max(0) + s.vertices.min(0)) / 2, 0, atol=1e-5)
    assert np.abs(a.vertices - b.vertices).max() > 0.01 and np.abs(a.vertices - car.vertices).max() > 0.01
    same = augment_shape(car, ShapeAugmentation(0.0, 0.0, 0.0), np.random.default_rng(1))
    np.testing.assert_allclose(same.vertices, car.vertices, atol=1e-6)


def test_clean_world_keeps_the_sources_and_the_hard_world_dresses_each_image(car):
    clean = split_instances([car], 3, "car", WorldSettings.clean(), (0, 0))
    assert all(s is car for s in clean)
    hard = split_instances([car], 3, "car", WorldSettings(), (0, 0))
    assert len({s.name for s in hard}) == 3
    assert not np.array_equal(hard[0].vertices, hard[1].vertices)

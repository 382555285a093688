"""The annotated protocols (stages few_shot and supervised): the few-shot rotation composition (checked against
the emulator's exact poses), the scale of annotated views, the classifier's angle classes, and both stages end to
end on a tiny chain."""

from __future__ import annotations

import json

import numpy as np
import pytest

from meshpose.geometry.pose import geodesic_distance, pascal_pose_to_rotmat, rot_z, rotmat_to_pascal_pose
from meshpose.model.camera import VirtualCamera
from meshpose.model.orbit_calibration import orbit_rotations, view_silhouettes
from meshpose.model.supervised import AngleBins
from meshpose.model.visual_hull import known_pose_scale
from pipeline.params import resolve_params
from schemas.evaluate import PredictionRow
from schemas.generate import TrueViewPoseRow
from schemas.parquet import read_rows
from stages.base import STAGE_NAMES, ConfigError, Workspace
from stages.catalog.truth import annotations
from stages.catalog.views import view_sets
from stages.few_shot import annotated_ids
from stages.registry import stage_module

TINY = ["prepare.num_train=3", "prepare.num_test=3", "prepare.image_size=96", "generate.num_views=8",
        "train.epochs=1", "merge.finetune_epochs=1", "evaluate.refine_steps=2", "evaluate.overlays=0"]


def _chain(root, sets, stop):
    params = resolve_params("smoke", sets)
    ws = Workspace(root)
    for name in STAGE_NAMES[:STAGE_NAMES.index(stop) + 1]:
        stage_module(name).run(params, ws)
    return ws, params


@pytest.fixture(scope="module")
def exact_views(tmp_path_factory):
    """prepare → generate with the emulator's pose errors off (σ = 0, no Janus flips, no orbit tilt)."""
    sets = TINY + ["generate.sigma_azimuth_deg=0", "generate.sigma_elevation_deg=0", "generate.janus_p=0",
                   "generate.orbit_tilt_sigma_deg=0", "generate.num_views=84"]
    return _chain(tmp_path_factory.mktemp("exact"), sets, "generate")


@pytest.fixture(scope="module")
def noisy_views(tmp_path_factory):
    return _chain(tmp_path_factory.mktemp("noisy"), TINY + ["generate.num_views=84"], "generate")


def _protocol_vs_truth(ws) -> np.ndarray:
    """Geodesic angle (°) between each view's protocol rotation and the emulator's true rotation."""
    sets = view_sets(ws, "generate")
    gt = annotations(ws, list(sets))
    truth = {(r.object_id, r.view_index): np.reshape(r.rotation, (3, 3))
             for r in read_rows(ws.hidden_dir("generate") / "true_view_poses.parquet", TrueViewPoseRow)}
    errors = []
    for oid, vs in sets.items():
        g = gt[oid]
        R = orbit_rotations(vs.deltas_deg, g.elevation_deg, g.theta_deg, g.azimuth_deg).numpy()
        for view, Rm in zip(vs.rows, R, strict=True):
            errors.append(np.degrees(geodesic_distance(Rm, truth[(oid, view.view_index)])))
    return np.asarray(errors)


def test_few_shot_rotations_are_the_emulators_exact_poses_without_noise(exact_views):
    ws, _ = exact_views
    errors = _protocol_vs_truth(ws)
    assert len(errors) == 3 * 84
    assert errors.max() < 1e-4


def test_with_noise_they_differ_by_the_noise_only(noisy_views):
    # not vacuous: with σ_az 10°, σ_el 5° and Janus flips the nominal orbit is off (and flips are ≈ 180° off)
    ws, _ = noisy_views
    errors = _protocol_vs_truth(ws)
    assert np.median(errors) > 2.0
    assert np.mean(errors < 45) > 0.8


def test_rotation_is_the_object_frame_orbit_formula():
    # independent check of the composition: (a₀ + Δaz, e₀ + Δel, θ₀) in the object frame, elevation clipped
    deltas = np.array([(0.0, 0.0), (90.0, 15.0), (-180.0, 45.0), (0.0, 75.0)])
    R = orbit_rotations(deltas, 20.0, 5.0, 30.0).numpy()
    for Rm, (a, e) in zip(R, [(30, 20), (120, 35), (-150, 65), (30, 89)], strict=True):
        expected = pascal_pose_to_rotmat(np.radians(a), np.radians(e), np.radians(5.0))
        np.testing.assert_allclose(Rm, expected, atol=1e-12)
    # the Δ = (0, 0) view is the annotated image's own pose: the camera centre looks at the object from (a₀, e₀)
    a, e, t = rotmat_to_pascal_pose(R[0])
    np.testing.assert_allclose(np.degrees([a, e, t]), [30.0, 20.0, 5.0], atol=1e-9)


def test_annotated_ids_are_nested_and_need_enough_images():
    ids = [f"train_{i:05d}" for i in (3, 0, 2, 1)]
    assert annotated_ids(ids, 2, "few_shot") == ["train_00000", "train_00001"]
    assert set(annotated_ids(ids, 2, "few_shot")) <= set(annotated_ids(ids, 3, "few_shot"))
    with pytest.raises(ConfigError, match="num_train"):
        annotated_ids(ids, 5, "few_shot")


def test_annotations_keep_only_the_k_rows(exact_views):
    ws, _ = exact_views
    rows = annotations(ws, ["train_00001"])
    assert list(rows) == ["train_00001"]
    with pytest.raises(ConfigError):
        annotations(ws, ["train_09999"])


@pytest.mark.parametrize("zoom", [1.0, 1.3])
def test_known_pose_scale_measures_the_apparent_size(zoom):
    from meshpose.geometry.views import paper_view_grid_deg
    from meshpose.synth import EmulatorNoise, emulate_views, make_shape

    camera = VirtualCamera(image_size=64)
    pose = np.radians([40.0, 15.0, 0.0])
    deltas = paper_view_grid_deg(24)
    views = emulate_views(make_shape("car", 3), pose, deltas, 64, camera.focal_px * zoom, camera.distance,
                          EmulatorNoise.exact(), np.random.default_rng(0))
    R = pascal_pose_to_rotmat(*views.true_poses.T)
    masks = view_silhouettes(views.images)
    s = known_pose_scale(masks, R, 64, camera.focal_px, camera.distance)
    assert s == pytest.approx(zoom, rel=0.15)
    assert known_pose_scale(masks[:2], R[:2], 64, camera.focal_px, camera.distance) == 1.0  # too few views


def test_angle_bins_round_trip():
    az = AngleBins(24, 0.0, 360.0, circular=True)
    assert list(az.index(np.array([0.0, 7.4, 7.6, 359.0, -10.0]))) == [0, 0, 1, 0, 23]
    one_hot = np.eye(24)[[0, 5]]
    np.testing.assert_allclose(az.decode(one_hot)[:, 0], [0.0, 75.0], atol=1e-9)
    el = AngleBins(18, -90.0, 90.0)
    assert list(el.index(np.array([-90.0, 0.0, 5.0, 95.0]))) == [0, 9, 9, 17]
    np.testing.assert_allclose(el.decode(np.eye(18)[[9]])[:, 0], [5.0])
    # neighbours pull the estimate towards them (sub-bin refinement)
    probs = np.zeros((1, 24))
    probs[0, [2, 3]] = [0.5, 0.5]
    assert 30.0 < az.decode(probs)[0, 0] < 45.0


def test_inplane_augmentation_adds_to_theta_label():
    # the classifier's labels come from R' = Rz(φ)·R (meshpose.model.augment): θ' = θ + φ, a and e unchanged
    R = pascal_pose_to_rotmat(np.radians(200.0), np.radians(25.0), np.radians(4.0))
    a, e, t = rotmat_to_pascal_pose(rot_z(np.radians(9.0)) @ R)
    np.testing.assert_allclose(np.degrees([a % (2 * np.pi), e, t]), [200.0, 25.0, 13.0], atol=1e-9)


@pytest.fixture(scope="module")
def tiny_chain(tmp_path_factory):
    """prepare … superres on 3 training images."""
    return _chain(tmp_path_factory.mktemp("chain"), TINY, "superres")


def _run(ws, stage, sets):
    params = resolve_params("smoke", TINY + sets)
    stage_module(stage).run(params, ws)
    out = ws.stage_dir(stage)
    return json.loads((out / "metrics.json").read_text()), read_rows(out / "predictions.parquet", PredictionRow)


@pytest.mark.parametrize("k,unannotated", [(2, 1), (3, 0)])
def test_few_shot_end_to_end(tiny_chain, k, unannotated):
    ws, _ = tiny_chain
    saved, rows = _run(ws, "few_shot", [f"few_shot.k={k}"])
    m, info = saved["metrics"], saved["info"]
    assert m["protocol"] == f"few_shot_{k}" and m["category"] == "car" and m["count"] == 3
    assert 0.0 <= m["acc30"] <= 1.0 and 0.0 <= m["median_deg"] <= 180.0
    assert info["annotated"] == k and info["unannotated"] == unannotated
    if unannotated:
        assert info["anchor_rotation_deg"] < 1e-3  # the anchor keeps the object frame
    assert all(0.5 < s < 2.5 for s in info["scales"].values())
    assert {r.protocol for r in rows} == {m["protocol"]} and not any(r.aligner for r in rows)
    from meshpose.inference.model import load_category_model

    assert load_category_model(ws.stage_dir("few_shot")).settings.frame == "object"


def test_few_shot_needs_k_training_images(tiny_chain):
    ws, _ = tiny_chain
    with pytest.raises(ConfigError, match="num_train"):
        _run(ws, "few_shot", ["few_shot.k=4"])


@pytest.mark.parametrize("data", ["views", "inputs"])
def test_supervised_end_to_end(tiny_chain, data):
    ws, _ = tiny_chain
    saved, rows = _run(ws, "supervised", ["supervised.k=2", f"supervised.data={data}"])
    m, info = saved["metrics"], saved["info"]
    assert m["protocol"] == "supervised_2" and m["count"] == 3
    assert info["images"] == (2 * 8 if data == "views" else 2)
    assert np.isfinite(info["final_loss"])
    # three hypotheses per image (the top azimuth classes), all proper rotations
    Rs = np.array([np.reshape(r.rotation, (3, 3)) for r in rows])
    assert len(rows) == 3 * 3
    np.testing.assert_allclose(np.linalg.det(Rs), 1.0, atol=1e-6)
    from meshpose.model.supervised import load_classifier

    model, classes, size = load_classifier(ws.stage_dir("supervised") / "classifier.pt")
    assert classes.azimuth_bins == 24 and size == 64


def test_a_disabled_upper_bound_leaves_no_old_model_behind(tmp_path):
    from schemas.model import ENCODER_FILE, FOREGROUND_HEAD_FILE, HULL_FILE, MESH_FILE, PHOTO_POSES_FILE

    ws = Workspace(tmp_path)
    out = ws.stage_dir("upper_bound")
    out.mkdir(parents=True, exist_ok=True)
    files = (ENCODER_FILE, MESH_FILE, HULL_FILE, PHOTO_POSES_FILE, FOREGROUND_HEAD_FILE)
    for name in files:
        (out / name).write_bytes(b"old")
    stage_module("upper_bound").run(resolve_params("smoke", ["upper_bound.enabled=false"]), ws)
    assert not [p.name for p in out.iterdir() if p.name in files]

"""The search's elevation prior: a camera's elevation is the PASCAL3D+ one; the band is the training photos'
elevations' mean ± k standard deviations; the penalty is zero inside it and grows by ``weight`` per radian outside,
whatever the azimuth and roll; the estimator adds it to every hypothesis's score, and the merge writes the photos'
poses that feed it (the upper bound its training photos' true ones)."""

from dataclasses import replace

import numpy as np
import pytest

from meshpose.geometry.pose import pascal_pose_to_rotmat, rotmat_to_elevation
from meshpose.inference.elevation_prior import ElevationPrior
from meshpose.inference.predictor import PoseEstimator, SearchSettings
from schemas.merge import AlignmentRow
from schemas.parquet import read_rows
from schemas.train import CalibrationRow

# a coarse grid keeps the test fast (as test_predictor's)
COARSE = (np.arange(0.0, 360.0, 30.0), np.array([-30.0, 0.0, 30.0, 60.0]), np.array([-30.0, 0.0, 30.0]))


def _poses(elevations_deg, rng) -> np.ndarray:
    n = len(elevations_deg)
    return pascal_pose_to_rotmat(rng.uniform(0, 2 * np.pi, n), np.radians(elevations_deg), rng.uniform(-1, 1, n))


def test_camera_elevation_is_the_pascal_elevation():
    rng = np.random.default_rng(0)
    elevations = rng.uniform(-89, 89, 50)
    np.testing.assert_allclose(rotmat_to_elevation(_poses(elevations, rng)), np.radians(elevations), atol=1e-12)


def test_the_band_is_the_photos_mean_elevation_plus_minus_k_standard_deviations():
    rng = np.random.default_rng(1)
    photos = _poses([-5.0, 12.0, 30.0, 3.0], rng)       # mean 10°, std 13.1°
    std = np.std(np.radians([-5.0, 12.0, 30.0, 3.0]))
    prior = ElevationPrior.from_photos(photos, weight=2.0, sigmas=1.5)
    assert [prior.low, prior.high] == pytest.approx([np.radians(10.0) - 1.5 * std, np.radians(10.0) + 1.5 * std])
    assert prior.weight == 2.0
    assert ElevationPrior.from_photos(photos, weight=0.0, sigmas=1.0) is None
    assert ElevationPrior.from_photos(photos[:1], weight=1.0, sigmas=1.0) is None    # no spread from one photo
    assert ElevationPrior.from_photos(None, weight=1.0, sigmas=1.0) is None


def test_the_penalty_is_zero_inside_and_linear_outside_whatever_the_azimuth_and_roll():
    rng = np.random.default_rng(2)
    prior = ElevationPrior(low=np.radians(-15.0), high=np.radians(40.0), weight=3.0)
    elevations = np.array([-40.0, -15.0, 0.0, 25.0, 40.0, 60.0])
    expected = -3.0 * np.radians([25.0, 0.0, 0.0, 0.0, 0.0, 20.0])
    for _ in range(3):          # other azimuths and rolls, the same penalties
        np.testing.assert_allclose(prior(_poses(elevations, rng)), expected, atol=1e-9)


def test_the_estimator_adds_the_prior_to_every_hypothesis(smoke_model_workspace):
    """Without refinement each hypothesis's score is the same pose's score without the prior plus the prior, and
    the hypotheses come best first: a band far above every pose the search finds lowers them all."""
    off = PoseEstimator.load(smoke_model_workspace, SearchSettings(refine_steps=5, silhouette_refine_iterations=0,
                                                                   elevation_prior_weight=0.0), grid=COARSE)
    assert off.model.photo_rotations is not None and off.prior is None
    high = replace(off.model, photo_rotations=_poses([79.0, 80.0, 81.0], np.random.default_rng(3)))
    search = off.search.model_copy(update={"elevation_prior_weight": 2.0, "elevation_prior_sigmas": 0.1})
    on = PoseEstimator(high, search, off.grid)
    crops = np.random.default_rng(4).integers(0, 255, (2, *[on.camera.image_size] * 2, 3), dtype=np.uint8)
    for with_prior, without in zip(on.estimate_crops(crops, 3), off.estimate_crops(crops, 3), strict=True):
        assert [h.score for h in with_prior] == sorted((h.score for h in with_prior), reverse=True)
        for h in with_prior:
            twin = min(without, key=lambda w: np.abs(w.rotation - h.rotation).max())
            np.testing.assert_allclose(twin.rotation, h.rotation, atol=1e-9)
            penalty = on.prior(h.rotation[None])[0]
            assert penalty < 0
            assert h.score == pytest.approx(twin.score + penalty)


def test_the_merge_writes_the_photos_cameras_in_the_category_frame(smoke_model_workspace):
    """One per merged instance, in its order: its input camera (azimuth 0, the calibrated elevation and roll) seen
    from the category frame through its alignment."""
    model = PoseEstimator.load(smoke_model_workspace, grid=COARSE).model
    merge = smoke_model_workspace / "artifacts" / "merge"
    rows = read_rows(merge / "alignments.parquet", AlignmentRow)
    assert len(model.photo_rotations) == sum(r.merged for r in rows)
    calibrated = {r.object_id: r for r in read_rows(smoke_model_workspace / "artifacts" / "train" /
                                                    "calibration.parquet", CalibrationRow)}
    merged = [r for r in rows if r.merged]
    for row, photo in zip(merged, model.photo_rotations, strict=True):
        c = calibrated[row.object_id]
        R_input = pascal_pose_to_rotmat(0.0, np.radians(c.elevation_deg), np.radians(c.theta_deg))
        np.testing.assert_allclose(photo, R_input @ np.asarray(row.rotation).reshape(3, 3).T, atol=1e-9)


def test_the_upper_bound_writes_the_training_photos_true_poses(smoke_model_workspace):
    from stages.base import Workspace
    from stages.catalog.images import training_segments
    from stages.catalog.truth import annotations

    model = PoseEstimator.load(smoke_model_workspace / "artifacts" / "upper_bound", grid=COARSE).model
    ws = Workspace(smoke_model_workspace)
    rows = training_segments(ws)
    truth = annotations(ws, [r.image_id for r in rows])
    assert len(model.photo_rotations) == len(rows)
    for row, photo in zip(rows, model.photo_rotations, strict=True):
        g = truth[row.image_id]
        expected = pascal_pose_to_rotmat(*np.radians([g.azimuth_deg, g.elevation_deg, g.theta_deg]))
        np.testing.assert_allclose(photo, expected, atol=1e-9)


def test_the_refinement_climbs_the_sum_with_the_prior_in_it(smoke_model_workspace):
    """With the silhouette refinement each hypothesis's score is features + prior + weight × silhouette at its
    refined pose: the prior is inside the sum the pattern search climbs, not added after it."""
    from meshpose.inference.gather import feature_map_scorer
    from meshpose.inference.silhouette import silhouette_agreement

    base = PoseEstimator.load(smoke_model_workspace, SearchSettings(refine_steps=5, silhouette_refine_iterations=2),
                              grid=COARSE)
    high = replace(base.model, photo_rotations=_poses([79.0, 80.0, 81.0], np.random.default_rng(3)))
    on = PoseEstimator(high, base.search.model_copy(update={"elevation_prior_weight": 2.0,
                                                            "elevation_prior_sigmas": 0.1}), base.grid)
    S = on.camera.image_size
    crops = np.random.default_rng(5).integers(0, 255, (1, S, S, 3), dtype=np.uint8)
    mask = np.zeros((S, S), bool)
    mask[S // 4: 3 * S // 4, S // 8: 7 * S // 8] = True
    fmap = on.model.feature_maps(crops)
    hyps = on.estimate_maps(fmap, 3, [mask])[0]
    R = np.stack([h.rotation for h in hyps])
    scorer = feature_map_scorer(fmap[0], on.model.vertices, on.features, on.camera, None, 0.0)
    expected = np.asarray(scorer(R), np.float64).reshape(-1) + on.prior(R) + \
        on.search.silhouette_weight * silhouette_agreement(on.model.hulls, R, mask, on.camera)
    np.testing.assert_allclose([h.score for h in hyps], expected, rtol=1e-5, atol=1e-5)

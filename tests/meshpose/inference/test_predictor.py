"""meshpose.inference.predictor: PoseEstimator on a smoke-trained model (trained once per session), the object
locator, the crop and its inversion (the overlay's projection), alignment and bad inputs."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from meshpose.backends.crop import warp_mask, warp_to_canvas
from meshpose.geometry.pose import geodesic_distance, pascal_pose_to_rotmat, project_points
from meshpose.imageio import ImageReadError
from meshpose.inference.grid import PoseGrid
from meshpose.inference.locate import CropInfo, ObjectNotFoundError, crop_object, is_white_background, locate_object
from meshpose.inference.predictor import PoseEstimator
from meshpose.model.camera import VirtualCamera
from schemas.parquet import ArtifactError, read_rows
from schemas.prepare import ImageRow

# A coarse grid keeps the tests fast (the default is evaluate's 11,856 poses).
COARSE = (np.arange(0.0, 360.0, 30.0), np.array([-30.0, 0.0, 30.0, 60.0]), np.array([-30.0, 0.0, 30.0]))


@pytest.fixture(scope="session")
def workspace(smoke_model_workspace) -> Path:
    return smoke_model_workspace


@pytest.fixture(scope="session")
def estimator(workspace) -> PoseEstimator:
    return PoseEstimator.load(workspace / "artifacts" / "merge", grid=COARSE, refine_steps=5)


@pytest.fixture(scope="session")
def test_rows(workspace) -> list[ImageRow]:
    rows = read_rows(workspace / "artifacts" / "prepare" / "images.parquet", ImageRow)
    return [r for r in rows if r.split == "test"][:3]


def _is_rotation(R) -> bool:
    R = np.asarray(R, float)
    return R.shape == (3, 3) and np.allclose(R @ R.T, np.eye(3), atol=1e-6) and np.isclose(np.linalg.det(R), 1.0)


# --------------------------------------------------------------------------------------------- prediction
def test_predict_returns_top_k_sorted_valid_rotations(estimator, workspace, test_rows):
    for row in test_rows:
        hyps = estimator.predict(workspace / row.path, top_k=3)
        assert 1 <= len(hyps) <= 3  # at most top_k: refined starts that converge onto a better one are dropped
        scores = [h.score for h in hyps]
        assert scores == sorted(scores, reverse=True) and np.isfinite(scores).all()
        for h in hyps:
            assert _is_rotation(h.rotation)
            np.testing.assert_allclose(pascal_pose_to_rotmat(h.azimuth, h.elevation, h.theta), h.rotation, atol=1e-6)
        # distinct hypotheses (NMS: at least half the 20° radius apart after refinement)
        for i in range(len(hyps)):
            for j in range(i + 1, len(hyps)):
                assert np.degrees(geodesic_distance(hyps[i].rotation, hyps[j].rotation)) >= 10.0 - 1e-6


def test_white_background_is_located_by_threshold_at_the_true_box(estimator, workspace, test_rows):
    row = test_rows[0]
    pred = estimator.estimate(workspace / row.path, top_k=2)
    assert pred.crop.located_by == "threshold"
    # prepare's box is the object's tight box; the photo's ground shadow may widen the located one, never shrink it
    x0, y0, x1, y1 = pred.crop.box
    t0, u0, t1, u1 = row.box
    assert x0 <= t0 + 1 and y0 <= u0 + 1 and x1 >= t1 - 1 and y1 >= u1 - 1
    assert max(x1 - x0, y1 - y0) <= 1.35 * max(t1 - t0, u1 - u0)
    assert pred.crop.mask is not None and pred.crop.mask.shape == pred.image.shape[:2]


def test_array_input_and_given_box_match_the_path_input(estimator, workspace, test_rows):
    row = test_rows[1]
    located = estimator.estimate(workspace / row.path, top_k=2)
    by_path = located.hypotheses
    image = cv2.cvtColor(cv2.imread(str(workspace / row.path)), cv2.COLOR_BGR2RGB)
    by_array = estimator.predict(image, top_k=2)
    # the box the segmentation found, with its mask for the silhouette term
    pred_box = estimator.estimate(image, box=located.crop.box, top_k=2, object_mask=located.crop.mask)
    assert pred_box.crop.located_by == "box" and np.array_equal(pred_box.crop.mask, located.crop.mask)
    for a, b, c in zip(by_path, by_array, pred_box.hypotheses, strict=True):
        np.testing.assert_allclose(a.rotation, b.rotation, atol=1e-6)
        np.testing.assert_allclose(a.rotation, c.rotation, atol=1e-6)
        assert a.score == pytest.approx(c.score)


def test_the_silhouette_term_needs_the_models_hulls_and_a_mask(estimator, workspace, test_rows):
    """With a box and no mask the search is the features' alone (as with the term switched off); with the
    segmentation's mask every hypothesis gains weight × its hulls' agreement."""
    from meshpose.inference.silhouette import silhouette_agreement

    assert estimator.model.hulls is not None and estimator.search.silhouette_weight > 0
    image = cv2.cvtColor(cv2.imread(str(workspace / test_rows[2].path)), cv2.COLOR_BGR2RGB)
    one_crop = estimator.search.model_copy(update={"box_centre_shifts_px": (),  # and crop_fit: one crop for all
                                                   "silhouette_refine_iterations": 0})
    on = PoseEstimator(estimator.model, one_crop, estimator.grid, crop_fit=0.74)
    off = PoseEstimator(estimator.model, one_crop.model_copy(update={"silhouette_weight": 0.0}), estimator.grid,
                        crop_fit=0.74)
    located = on.estimate(image, top_k=2)
    features_only = off.estimate(image, box=located.crop.box, top_k=2, object_mask=located.crop.mask)
    box_only = on.estimate(image, box=located.crop.box, top_k=2)
    assert [h.score for h in box_only.hypotheses] == pytest.approx([h.score for h in features_only.hypotheses])
    crop_mask = warp_mask(located.crop.mask, located.crop.transform, estimator.camera.image_size)
    for h in located.hypotheses:
        twin = min(features_only.hypotheses, key=lambda f: geodesic_distance(f.rotation, h.rotation))
        assert geodesic_distance(twin.rotation, h.rotation) < 1e-6
        gain = silhouette_agreement(estimator.model.hulls, h.rotation, crop_mask, estimator.camera)[0]
        assert gain > 0.3
        assert h.score == pytest.approx(twin.score + estimator.search.silhouette_weight * gain)


def test_the_silhouette_refinement_moves_given_crops_and_leaves_box_crops_alone(workspace, test_rows):
    """estimate_crops (crops at the object's own centre and scale, evaluate's known crops) refines: the best score
    never drops and the pose moves; estimate with a box or a segmentation (its fit and centre searches) does
    not, so it gives the same hypotheses with the refinement on or off."""
    from meshpose.inference.predictor import SearchSettings

    search = SearchSettings(box_centre_shifts_px=(-3.0, 0.0, 3.0), refine_steps=5, silhouette_refine_iterations=3)
    on = PoseEstimator.load(workspace, search, grid=COARSE, crop_fit=(0.7, 0.8))
    off = PoseEstimator(on.model, search.model_copy(update={"silhouette_refine_iterations": 0}), on.grid,
                        crop_fit=(0.7, 0.8))
    image = cv2.cvtColor(cv2.imread(str(workspace / test_rows[1].path)), cv2.COLOR_BGR2RGB)
    boxed_on, boxed_off = on.estimate(image, top_k=2), off.estimate(image, top_k=2)
    assert boxed_on.crop.mask is not None and boxed_on.crop.transform == boxed_off.crop.transform
    for a, b in zip(boxed_on.hypotheses, boxed_off.hypotheses, strict=True):
        np.testing.assert_array_equal(a.rotation, b.rotation)
        assert a.score == b.score
    S = on.camera.image_size
    crop = warp_to_canvas(image, boxed_off.crop.transform, S)[None]
    mask = [warp_mask(boxed_off.crop.mask, boxed_off.crop.transform, S)]
    refined, unrefined = on.estimate_crops(crop, 2, mask)[0], off.estimate_crops(crop, 2, mask)[0]
    assert refined[0].score >= unrefined[0].score - 1e-9
    assert geodesic_distance(refined[0].rotation, unrefined[0].rotation) > 0
    assert on.estimate_crops(crop, 2, mask, refine=False)[0][0].score == unrefined[0].score


def test_feature_masks_fill_only_the_crops_without_a_mask(workspace, test_rows, monkeypatch):
    """With ``feature_masks`` a crop given no mask gets the model's own (its foreground head seeding GrabCut), a
    crop given one keeps it; off, the crops are searched as they were given."""
    from meshpose.inference.predictor import SearchSettings

    on = PoseEstimator.load(workspace, SearchSettings(feature_masks=True, refine_steps=0), grid=COARSE)
    off = PoseEstimator(on.model, on.search.model_copy(update={"feature_masks": False}), on.grid)
    assert on.model.foreground_head is not None
    image = cv2.cvtColor(cv2.imread(str(workspace / test_rows[0].path)), cv2.COLOR_BGR2RGB)
    located = off.estimate(image, top_k=1)
    S = on.camera.image_size
    crops = np.stack([warp_to_canvas(image, located.crop.transform, S)] * 2)
    given = warp_mask(located.crop.mask, located.crop.transform, S)
    seen = {}
    for name, est in (("on", on), ("off", off)):
        real = est.estimate_maps
        monkeypatch.setattr(est, "estimate_maps", lambda maps, top_k, masks, refine, real=real, name=name: (
            seen.__setitem__(name, masks), real(maps, top_k, masks, refine))[1])
        est.estimate_crops(crops, 1, [None, given])
    assert seen["off"][0] is None and seen["off"][1] is given
    own = on.model.foreground_head.mask(on.model.feature_maps(crops)[0], crops[0])
    assert seen["on"][1] is given and seen["on"][0] is not None
    np.testing.assert_array_equal(seen["on"][0], own)
    # on a white-background smoke photo the smoke model's (a few epochs of training) own mask overlaps segment's
    assert (own & given).sum() / (own | given).sum() > 0.3


def test_alignment_maps_hypotheses_to_the_object_frame(workspace, estimator, test_rows):
    from scipy.spatial.transform import Rotation

    A = Rotation.from_euler("zyx", [40, -15, 70], degrees=True).as_matrix()
    path = workspace / test_rows[0].path
    plain = estimator.predict(path, top_k=2)
    moved = estimator.predict(path, top_k=2, alignment=A)
    at_load = PoseEstimator.load(workspace / "artifacts" / "merge", grid=estimator.grid, refine_steps=5,
                                 alignment=A).predict(path, top_k=2)
    for p, m, q in zip(plain, moved, at_load, strict=True):
        np.testing.assert_allclose(m.rotation, p.rotation @ A, atol=1e-6)
        np.testing.assert_allclose(q.rotation, m.rotation, atol=1e-6)
        np.testing.assert_allclose(pascal_pose_to_rotmat(m.azimuth, m.elevation, m.theta), m.rotation, atol=1e-6)
        assert m.score == p.score
    with pytest.raises(ValueError, match="not a rotation"):
        estimator.predict(path, alignment=np.diag([1.0, 1.0, -1.0]))


def test_load_takes_a_workspace_root_and_checks_the_grid_camera(workspace):
    est = PoseEstimator.load(workspace, grid=COARSE, refine_steps=0)
    assert est.model_dir == workspace / "artifacts" / "merge"
    assert est.category == "car" and est.extent[1] == 0.5
    other = PoseGrid.build(np.eye(3, dtype=np.float32), (est.camera.image_size + 8, 100.0, 5.0), [0.0], [0.0], [0.0])
    with pytest.raises(ValueError, match="another camera"):
        PoseEstimator.load(workspace, grid=other)
    with pytest.raises(ArtifactError):
        PoseEstimator.load(workspace / "nothing_here")
    with pytest.raises(ValueError, match="crop_fit"):
        PoseEstimator.load(workspace, grid=COARSE, crop_fit=0.0)
    with pytest.raises(ValueError, match="crop_fit"):
        PoseEstimator.load(workspace, grid=COARSE, crop_fit=[])


def test_fit_search_keeps_the_crop_whose_best_hypothesis_scores_highest(workspace, test_rows, monkeypatch):
    """box_crop_choice='best': the fit search's crops in one call, the highest-scoring one kept."""
    from meshpose.inference.locate import FIT_SEARCH
    from meshpose.inference.predictor import SearchSettings

    estimator = PoseEstimator.load(workspace, SearchSettings(box_crop_choice="best"), grid=COARSE, refine_steps=5)
    assert estimator.crop_fits == FIT_SEARCH  # fast mode searches by default
    real = PoseEstimator.estimate_crops
    seen = []

    def rescored(self, crops, top_k=3, masks=None, refine=True):
        out = real(self, crops, top_k, masks, refine)
        seen.append(len(crops))
        if len(seen) > 1 and len(crops) != len(self.crop_fits):  # the centre search after the fit search
            return out
        # make the fourth fit the best, whatever the model says
        return [[type(h)(h.rotation, h.azimuth, h.elevation, h.theta, h.score + (10.0 if i == 3 else 0.0))
                 for h in hyps] for i, hyps in enumerate(out)]

    monkeypatch.setattr(PoseEstimator, "estimate_crops", rescored)
    image = cv2.cvtColor(cv2.imread(str(workspace / test_rows[0].path)), cv2.COLOR_BGR2RGB)
    pred = estimator.estimate(image)
    assert seen[0] == len(FIT_SEARCH)
    assert pred.crop.fit == FIT_SEARCH[3] and pred.crop.to_dict()["fit"] == FIT_SEARCH[3]
    x0, y0, x1, y1 = pred.crop.box
    assert pred.crop.transform.scale == pytest.approx(FIT_SEARCH[3] * estimator.camera.image_size
                                                      / max(x1 - x0, y1 - y0))
    single = PoseEstimator.load(workspace, SearchSettings(box_crop_choice="best"), grid=COARSE, refine_steps=5,
                                crop_fit=0.78)
    seen.clear()
    assert single.crop_fits == (0.78,) and single.estimate(image).crop.fit == 0.78
    assert seen[0] == 1



def test_centre_shifts_keep_the_shifted_crop_only_when_it_scores_higher(workspace, test_rows, monkeypatch):
    """After the fit search, box_centre_shifts_px tries every (du, dv) pair at the chosen fit; the crop's centre
    moves by (du, dv) crop pixels, so the box's centre lands at S/2 − (du, dv); the unshifted crop stays when none
    beats it."""
    from meshpose.inference.predictor import SearchSettings

    search = SearchSettings(box_centre_shifts_px=(-3.0, 0.0, 3.0), refine_steps=5, box_crop_choice="best")
    estimator = PoseEstimator.load(workspace, search, grid=COARSE, crop_fit=(0.7, 0.8))
    real = PoseEstimator.estimate_crops
    calls = []

    def rescored(self, crops, top_k=3, masks=None, refine=True):
        out = real(self, crops, top_k, masks, refine)
        calls.append(len(crops))
        # the second fit by 10, then the favoured shift by 20 (it beats the unshifted crop whatever the model says)
        boost, by = [(1, 10.0), (favour, 20.0)][len(calls) - 1]
        return [[type(h)(h.rotation, h.azimuth, h.elevation, h.theta, h.score + (by if i == boost else 0.0))
                 for h in hyps] for i, hyps in enumerate(out)]

    monkeypatch.setattr(PoseEstimator, "estimate_crops", rescored)
    image = cv2.cvtColor(cv2.imread(str(workspace / test_rows[0].path)), cv2.COLOR_BGR2RGB)
    S = estimator.camera.image_size
    pairs = [(du, dv) for du in (-3.0, 0.0, 3.0) for dv in (-3.0, 0.0, 3.0) if (du, dv) != (0.0, 0.0)]
    favour = pairs.index((3.0, -3.0))
    pred = estimator.estimate(image)
    assert calls == [2, 8] and pred.crop.fit == 0.8
    x0, y0, x1, y1 = pred.crop.box
    assert pred.crop.transform.scale == pytest.approx(0.8 * S / max(x1 - x0, y1 - y0))
    np.testing.assert_allclose(pred.crop.transform.apply([(x0 + x1) / 2, (y0 + y1) / 2]), [S / 2 - 3, S / 2 + 3])

    calls.clear()
    favour = -1  # no shifted crop is boosted: their scores stay below the boosted unshifted one
    pred = estimator.estimate(image)
    x0, y0, x1, y1 = pred.crop.box
    np.testing.assert_allclose(pred.crop.transform.apply([(x0 + x1) / 2, (y0 + y1) / 2]), [S / 2, S / 2])

    calls.clear()  # a shift of 0 alone is the box's centre: nothing more to try
    PoseEstimator.load(workspace, search.model_copy(update={"box_centre_shifts_px": (0.0,)}), grid=COARSE,
                       crop_fit=0.8).estimate(image)
    assert calls == [1]

    calls.clear()  # reference mode searches one crop, as it searches one fit
    reference = PoseEstimator.load(workspace, search.model_copy(update={"mode": "reference", "reference_steps": 0}))
    reference.estimate(image, top_k=1)
    assert calls == [1]


def test_the_consensus_crop_choice_searches_every_fit_and_shift_and_keeps_the_crops_agreed_pose(
        workspace, test_rows, monkeypatch):
    """box_crop_choice='consensus': every fit × every (du, dv) pair searched in one call; the crop kept is the
    best-scoring of those whose best pose the most (score-weighted) crops found, not the single highest score,
    which 'best' keeps."""
    from meshpose.inference.predictor import SearchSettings

    search = SearchSettings(box_centre_shifts_px=(-3.0, 0.0, 3.0), refine_steps=5, box_crop_choice="consensus")
    estimator = PoseEstimator.load(workspace, search, grid=COARSE, crop_fit=(0.7, 0.8))
    real = PoseEstimator.estimate_crops
    calls = []
    agreed, odd = pascal_pose_to_rotmat(0.5, 0.2, 0.0), pascal_pose_to_rotmat(0.5 + np.pi, 0.2, 0.0)

    def voted(self, crops, top_k=3, masks=None, refine=True):
        out = real(self, crops, top_k, masks, refine)
        calls.append(len(crops))
        # every crop finds the agreed pose at 1.0 + i/1000, except crop 4, which finds the turned one at 1.05: the
        # highest score, but within the default temperature (0.1) of the 17 others
        return [[type(h)(odd if i == 4 else agreed, h.azimuth, h.elevation, h.theta, 1.05 if i == 4 else 1 + i / 1e3)
                 for h in hyps[:1]] for i, hyps in enumerate(out)]

    monkeypatch.setattr(PoseEstimator, "estimate_crops", voted)
    image = cv2.cvtColor(cv2.imread(str(workspace / test_rows[0].path)), cv2.COLOR_BGR2RGB)
    pred = estimator.estimate(image)
    assert calls == [2 * 9]
    np.testing.assert_allclose(pred.hypotheses[0].rotation, agreed)
    # the last crop (fit 0.8, shift (3, 3)) scores highest among the agreeing ones
    S = estimator.camera.image_size
    x0, y0, x1, y1 = pred.crop.box
    assert pred.crop.fit == 0.8 and pred.hypotheses[0].score == pytest.approx(1.017)
    np.testing.assert_allclose(pred.crop.transform.apply([(x0 + x1) / 2, (y0 + y1) / 2]), [S / 2 - 3, S / 2 - 3])

    calls.clear()  # the highest score alone: the odd crop (the fit search's first fit, unshifted)
    best = PoseEstimator.load(workspace, search.model_copy(update={"box_crop_choice": "best"}), grid=COARSE,
                              crop_fit=(0.7, 0.8))
    np.testing.assert_allclose(best.estimate(image).hypotheses[0].rotation, odd)


def test_a_pose_fitted_recrop_lays_the_box_onto_the_hulls_at_the_best_pose(workspace, test_rows, monkeypatch):
    """box_pose_recrops: after the fit and centre searches, the crop is made again so the box's centre lands on the
    centre of the hulls' box projected at the best hypothesis, at the geometric mean of their sizes, and searched
    there with the silhouette refinement; 0 leaves the crop of the searches."""
    from meshpose.inference import predictor
    from meshpose.inference.predictor import SearchSettings

    search = SearchSettings(box_centre_shifts_px=(0.0,), refine_steps=5, box_pose_recrops=1)
    estimator = PoseEstimator.load(workspace, search, grid=COARSE, crop_fit=(0.7, 0.8))
    assert estimator.model.hulls
    real_box, real_crops = predictor.hull_box, PoseEstimator.estimate_crops
    targets, refines = [], []

    def spied_box(hulls, rotation, camera):
        targets.append(real_box(hulls, rotation, camera))
        return targets[-1]

    def spied_crops(self, crops, top_k=3, masks=None, refine=True):
        refines.append((len(crops), refine))
        return real_crops(self, crops, top_k, masks, refine)

    monkeypatch.setattr(predictor, "hull_box", spied_box)
    monkeypatch.setattr(PoseEstimator, "estimate_crops", spied_crops)
    image = cv2.cvtColor(cv2.imread(str(workspace / test_rows[0].path)), cv2.COLOR_BGR2RGB)
    pred = estimator.estimate(image)
    assert refines == [(2, False), (1, True)] and len(targets) == 1
    u0, v0, u1, v1 = targets[0]
    x0, y0, x1, y1 = pred.crop.box
    np.testing.assert_allclose(pred.crop.transform.apply([(x0 + x1) / 2, (y0 + y1) / 2]),
                               [(u0 + u1) / 2, (v0 + v1) / 2], atol=1e-6)
    assert pred.crop.transform.scale == pytest.approx(np.sqrt((u1 - u0) * (v1 - v0) / ((x1 - x0) * (y1 - y0))))
    S = estimator.camera.image_size
    assert pred.crop.fit == pytest.approx(pred.crop.transform.scale * max(x1 - x0, y1 - y0) / S)

    refines.clear()
    off = PoseEstimator(estimator.model, search.model_copy(update={"box_pose_recrops": 0}), estimator.grid,
                        crop_fit=(0.7, 0.8))
    assert off.estimate(image).crop.fit in (0.7, 0.8) and refines == [(2, False)]


# ------------------------------------------------------------------------------------------------ overlay
def test_overlay_is_drawn_on_the_original_image(estimator, workspace, test_rows):
    pred = estimator.estimate(workspace / test_rows[0].path, top_k=1)
    picture = estimator.overlay(pred.image, pred.hypotheses[0], pred.crop)
    assert picture.shape == pred.image.shape and picture.dtype == np.uint8
    changed = np.any(picture != pred.image, axis=2)
    assert changed.mean() > 0.01
    # the drawing is around the object (the box centre), not elsewhere in the image
    rows, cols = np.nonzero(changed[20:])  # skip the label at the top
    cu, cv = pred.crop.principal
    assert abs(np.median(cols) - cu) < 20 and abs(np.median(rows) + 20 - cv) < 20
    # crop_info=None locates the object again: the same picture
    again = estimator.overlay(pred.image, pred.hypotheses[0])
    np.testing.assert_array_equal(again, picture)


# --------------------------------------------------------------------------------------- crop and inversion
def _info(box, camera, shape=(300, 400)) -> CropInfo:
    image = np.full(shape + (3,), 255, np.uint8)
    _, transform = crop_object(image, box, camera)
    return CropInfo(box, "box", transform, camera, shape)


@pytest.mark.parametrize("box", [(31.0, 38.0, 111.0, 90.0), (120.5, 10.0, 380.0, 290.0), (5.0, 200.0, 25.0, 260.0)])
def test_projection_lands_the_origin_at_the_box_centre(box):
    from scipy.spatial.transform import Rotation

    camera = VirtualCamera(image_size=64)
    info = _info(box, camera)
    centre = ((box[0] + box[2]) / 2, (box[1] + box[3]) / 2)
    S = camera.image_size
    # the long side spans 0.78 of the crop, centred
    assert info.transform.scale * max(box[2] - box[0], box[3] - box[1]) == pytest.approx(0.78 * S)
    np.testing.assert_allclose(info.transform.apply(centre), (S / 2, S / 2), atol=1e-9)
    points = np.random.default_rng(0).uniform(-0.5, 0.5, (20, 3))
    for R in Rotation.random(5, random_state=1).as_matrix():
        np.testing.assert_allclose(info.project(np.zeros((1, 3)), R)[0], centre, atol=1e-9)
        # composed intrinsics == the crop camera's projection mapped back through the crop
        uv_crop, _ = project_points(points, R, np.array([0, 0, -camera.distance]), camera.focal_px,
                                    np.array(camera.principal))
        np.testing.assert_allclose(info.project(points, R), info.transform.invert(uv_crop), atol=1e-9)


def test_crop_pixels_follow_the_transform():
    # a bright 3×3 square in the original image appears in the crop where transform.apply puts its centre
    image = np.full((200, 300, 3), 255, np.uint8)
    image[119:122, 179:182] = (0, 0, 0)  # pixels centred on u = 180.5, v = 120.5 (pixel-centre convention)
    camera = VirtualCamera(image_size=64)
    crop, transform = crop_object(image, (150.0, 100.0, 230.0, 160.0), camera)
    assert crop.shape == (64, 64, 3)
    dark = 255.0 - crop.astype(float).mean(axis=2)
    i, j = np.mgrid[:64, :64]
    found = ((dark * (j + 0.5)).sum() / dark.sum(), (dark * (i + 0.5)).sum() / dark.sum())
    np.testing.assert_allclose(found, transform.apply([180.5, 120.5]), atol=0.3)
    # outside the photo is white
    far, _ = crop_object(image, (280.0, 180.0, 300.0, 200.0), camera)
    assert (far[-5:, -5:] == 255).all()


# -------------------------------------------------------------------------------------------------- locating
def test_locate_uses_grabcut_on_a_cluttered_background():
    rng = np.random.default_rng(0)
    image = rng.integers(60, 140, (120, 160, 3)).astype(np.uint8)
    image[40:90, 50:120] = (230, 30, 30)
    assert not is_white_background(image)
    box, how, mask = locate_object(image)
    assert how == "grabcut" and mask is not None
    assert box == pytest.approx((50, 40, 120, 90), abs=4)


def test_bad_inputs_are_reported(estimator, tmp_path):
    with pytest.raises(ObjectNotFoundError):
        locate_object(np.full((64, 64, 3), 255, np.uint8))
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"not a png")
    with pytest.raises(ImageReadError):
        estimator.predict(bad)
    with pytest.raises(ValueError, match="box"):
        estimator.predict(np.zeros((64, 64, 3), np.uint8), box=(10, 10, 5, 20))
    with pytest.raises(ValueError, match="uint8"):
        estimator.predict(np.zeros((64, 64, 3), np.float32))
    with pytest.raises(ValueError, match="top_k"):
        estimator.predict(np.zeros((64, 64, 3), np.uint8), top_k=0)

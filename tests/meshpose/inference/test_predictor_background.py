"""What the search makes of an object's surroundings: search.background_weight hands the training clutter features
to the fast search (NeMo's clutter score); search.crop_background='white' whitens each crop outside its mask."""

import numpy as np
import pytest
import torch

import meshpose.inference.search as search
import meshpose.model.trainer as trainer
from meshpose.inference.model import CategoryModel
from meshpose.inference.predictor import PoseEstimator, SearchSettings
from meshpose.model.encoder import build_encoder
from meshpose.model.neural_mesh import make_icosphere
from schemas.model import ModelSettings


@pytest.mark.parametrize("weight, expect_clutter", [(0.0, False), (0.7, True)])
def test_clutter_features_reach_the_search_only_when_weighted(monkeypatch, weight, expect_clutter):
    seen = []

    def fake_search(fmap, vertices, feats, camera, grid, **kwargs):
        seen.append(kwargs)
        return []

    monkeypatch.setattr(search, "estimate_pose", fake_search)
    monkeypatch.setattr(trainer, "extract_features",
                        lambda encoder, crops, batch_size: torch.zeros(len(crops), 4, 8, 8))
    vertices, faces = make_icosphere(1, 0.55)
    clutter = np.eye(4, dtype=np.float32)[:3]
    settings = ModelSettings(encoder="resnet_tiny", d=4, stride=4, image_size=32, focal_px=100.0, distance=5.0,
                             icosphere_radius=0.55, icosphere_subdivisions=1)
    model = CategoryModel(build_encoder("resnet_tiny", d=4, stride=4), settings, vertices, faces,
                          np.zeros((len(vertices), 4), np.float32), clutter)
    estimator = PoseEstimator(model, SearchSettings(background_weight=weight, azimuth_step_deg=90.0,
                                                    elevation_deg=(0.0, 0.0, 10.0), theta_deg=(0.0, 0.0, 10.0)))
    estimator.estimate_crops(np.zeros((2, 32, 32, 3), np.uint8))
    assert len(seen) == 2
    for kwargs in seen:
        assert kwargs["background_weight"] == weight
        if expect_clutter:
            assert np.array_equal(np.asarray(kwargs["clutter_features"]), clutter)
        else:
            assert kwargs["clutter_features"] is None


def tiny_estimator(**search) -> PoseEstimator:
    vertices, faces = make_icosphere(1, 0.55)
    settings = ModelSettings(encoder="resnet_tiny", d=4, stride=4, image_size=32, focal_px=100.0, distance=5.0,
                             icosphere_radius=0.55, icosphere_subdivisions=1)
    model = CategoryModel(build_encoder("resnet_tiny", d=4, stride=4), settings, vertices, faces,
                          np.zeros((len(vertices), 4), np.float32), np.zeros((0, 4), np.float32))
    return PoseEstimator(model, SearchSettings(azimuth_step_deg=90.0, elevation_deg=(0.0, 0.0, 10.0),
                                               theta_deg=(0.0, 0.0, 10.0), **search))


@pytest.mark.parametrize("background", ["photo", "white"])
def test_the_crop_background_whitens_outside_the_mask_only_when_asked(monkeypatch, background):
    estimator = tiny_estimator(crop_background=background)
    seen = []
    monkeypatch.setattr(estimator.model, "feature_maps", lambda crops: seen.append(np.array(crops)) or
                        torch.zeros(len(crops), 4, 8, 8))
    crops = np.random.default_rng(0).integers(0, 200, (3, 32, 32, 3)).astype(np.uint8)
    mask = np.zeros((32, 32), bool)
    mask[8:20, 10:24] = True
    estimator.estimate_crops(crops, masks=[mask, None, np.zeros((32, 32), bool)], refine=False)
    got = seen[0]
    np.testing.assert_array_equal(got[1:], crops[1:])  # no mask, or an empty one: the crop as it is
    np.testing.assert_array_equal(got[0][mask], crops[0][mask])
    assert (got[0][~mask] == 255).all() if background == "white" else np.array_equal(got[0], crops[0])
    seen.clear()
    estimator.estimate_crops(crops)  # no masks at all: as it is
    np.testing.assert_array_equal(seen[0], crops)

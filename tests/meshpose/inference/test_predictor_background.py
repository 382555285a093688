"""search.background_weight hands the training clutter features to the fast search (NeMo's clutter score)."""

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

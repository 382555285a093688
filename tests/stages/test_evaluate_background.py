"""evaluate.background_weight hands the training clutter features to the fast search (NeMo's clutter score)."""

import numpy as np
import pytest
import torch

import meshpose.model.pose_search as pose_search
import meshpose.model.trainer as trainer
from meshpose.model.camera import VirtualCamera
from meshpose.model.neural_mesh import make_icosphere
from stages.evaluate import Config, PoseEstimatorRun


@pytest.mark.parametrize("weight, expect_clutter", [(0.0, False), (0.7, True)])
def test_clutter_features_reach_the_search_only_when_weighted(monkeypatch, weight, expect_clutter):
    seen = []

    def fake_search(fmap, vertices, feats, camera, grid, **kwargs):
        seen.append(kwargs)
        return []

    monkeypatch.setattr(pose_search, "estimate_pose", fake_search)
    monkeypatch.setattr(trainer, "extract_features",
                        lambda encoder, crops, batch_size: torch.zeros(len(crops), 4, 8, 8))
    vertices, faces = make_icosphere(1, 0.55)
    cfg = Config(background_weight=weight, azimuth_step_deg=90.0, elevation_deg=(0.0, 0.0, 10.0),
                 theta_deg=(0.0, 0.0, 10.0))
    run = PoseEstimatorRun(cfg, VirtualCamera(image_size=32), vertices, faces)
    clutter = np.eye(4, dtype=np.float32)[:3]
    run.estimate_all(None, np.zeros((len(vertices), 4), np.float32), np.zeros((2, 32, 32, 3), np.uint8), clutter)
    assert len(seen) == 2
    for kwargs in seen:
        assert kwargs["background_weight"] == weight
        if expect_clutter:
            assert torch.equal(kwargs["clutter_features"], torch.from_numpy(clutter))
        else:
            assert kwargs["clutter_features"] is None

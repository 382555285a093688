"""meshpose.inference.feature_mask and meshpose.model.foreground_head: masks from the model itself for crops
segment gave none (clutter), the head's fit on composited views, and the head's file."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from meshpose.inference.feature_mask import (
    ForegroundHead,
    centre_component,
    foreground_head_of,
    mask_from_probabilities,
)
from meshpose.model.foreground_head import fit_foreground_head
from schemas.io import ArtifactError
from schemas.merge import write_foreground_head
from schemas.model import FOREGROUND_HEAD_FILE

S = 64


class ColourCells(torch.nn.Module):
    """A stand-in encoder whose unit feature of a 4 × 4 cell is its mean (r, g, b, 0.5): the object's pure green
    is linearly separable from most texture colours, so a working fit must find it."""

    stride = 4

    def __init__(self):
        super().__init__()
        self.unused = torch.nn.Parameter(torch.zeros(1))  # extract_features reads the device from a parameter
        self.out_dim = 4

    def forward(self, x):
        cells = torch.nn.functional.avg_pool2d(x, self.stride)
        f = torch.cat([cells, torch.full_like(cells[:, :1], 0.5)], 1)
        return f / f.norm(dim=1, keepdim=True)


def _green_squares(n: int, rng) -> tuple[np.ndarray, np.ndarray]:
    """(n, S, S, 3) uint8 views on white with one pure green square each, and their (n, S, S) bool masks."""
    views = np.full((n, S, S, 3), 255, np.uint8)
    masks = np.zeros((n, S, S), bool)
    for i in range(n):
        y, x = rng.integers(8, 24, 2)
        h, w = rng.integers(20, 32, 2)
        views[i, y:y + h, x:x + w] = (0, 255, 0)
        masks[i, y:y + h, x:x + w] = True
    return views, masks


def test_probabilities_are_the_logistic_of_the_features_projection():
    head = ForegroundHead(np.array([2.0, -1.0], np.float32), 0.5)
    f = np.zeros((2, 3, 4), np.float32)
    f[0, 1, 2], f[1, 0, 0] = 1.0, 1.0
    p = head.probabilities(f)
    assert p.shape == (3, 4) and p.dtype == np.float32
    assert p[1, 2] == pytest.approx(1 / (1 + np.exp(-2.5)))
    assert p[0, 0] == pytest.approx(1 / (1 + np.exp(0.5)))
    assert p[2, 3] == pytest.approx(1 / (1 + np.exp(-0.5)))
    np.testing.assert_allclose(head.probabilities(torch.from_numpy(f)), p)
    with pytest.raises(ValueError, match="d=2"):
        head.probabilities(np.zeros((3, 2, 2), np.float32))


def test_the_centre_piece_is_kept_with_its_holes_filled():
    m = np.zeros((S, S), bool)
    m[20:44, 20:44] = True
    m[30:34, 30:34] = False        # a hole at the centre itself
    m[2:8, 2:8] = True             # another piece
    out = centre_component(m)
    assert out[20:44, 20:44].all() and not out[2:8, 2:8].any() and out.sum() == 24 * 24
    off_centre = np.zeros((S, S), bool)
    off_centre[0:10, 0:10] = True
    off_centre[50:54, 50:54] = True
    assert centre_component(off_centre).sum() == 100   # the centre empty: the largest piece
    assert not centre_component(np.zeros((S, S), bool)).any()


def test_grabcut_snaps_the_coarse_cells_to_the_objects_outline():
    rng = np.random.default_rng(0)
    crop = rng.integers(0, 256, (S, S, 3)).astype(np.uint8)            # clutter
    truth = np.zeros((S, S), bool)
    truth[18:46, 14:50] = True
    crop[truth] = (200, 30, 30)
    coarse = torch.nn.functional.avg_pool2d(torch.from_numpy(truth[None].astype(np.float32)), 4)[0].numpy()
    blurred = np.clip(torch.nn.functional.avg_pool2d(torch.from_numpy(coarse[None]), 3, 1, 1)[0].numpy() * 1.3, 0, 1)
    mask = mask_from_probabilities(blurred, crop)
    iou = (mask & truth).sum() / (mask | truth).sum()
    raw = np.kron(blurred > 0.5, np.ones((4, 4), bool))
    assert iou > 0.9 and iou > (raw & truth).sum() / (raw | truth).sum()
    assert mask_from_probabilities(np.full((16, 16), 0.2, np.float32), crop) is None
    with pytest.raises(ValueError, match="uint8"):
        mask_from_probabilities(blurred, crop.astype(np.float32))


def test_the_fitted_head_finds_the_object_on_textures_it_never_saw():
    rng = np.random.default_rng(1)
    views, _ = _green_squares(24, rng)
    encoder = ColourCells()
    head = fit_foreground_head(encoder, views, steps=150, batch_cells=4096, seed=0)
    again = fit_foreground_head(encoder, views, steps=150, batch_cells=4096, seed=0)
    np.testing.assert_array_equal(head.weight, again.weight)
    from meshpose.model.backgrounds import procedural_textures

    test_views, test_masks = _green_squares(6, np.random.default_rng(2))
    backgrounds = procedural_textures(6, S, seed=99)
    composites = np.where(test_masks[..., None], test_views, backgrounds)
    with torch.no_grad():
        maps = encoder(torch.from_numpy(composites).permute(0, 3, 1, 2).float() / 255)
    cells = torch.nn.functional.avg_pool2d(torch.from_numpy(test_masks[:, None].astype(np.float32)), 4)[:, 0].numpy()
    p = np.stack([head.probabilities(m) for m in maps])
    assert p[cells == 1].mean() > 0.8 and p[cells == 0].mean() < 0.3


def test_the_fit_holds_at_most_max_views_views_features(monkeypatch):
    import meshpose.model.trainer as trainer

    seen = []
    real = trainer.extract_features
    monkeypatch.setattr(trainer, "extract_features", lambda encoder, images, **kw: (seen.append(len(images)),
                                                                                     real(encoder, images, **kw))[1])
    views, _ = _green_squares(10, np.random.default_rng(3))
    fit_foreground_head(ColourCells(), views, steps=2, max_views=4)
    fit_foreground_head(ColourCells(), views, steps=2)
    assert seen == [4, 10]


def test_a_model_folders_head_is_read_back_and_checked(tmp_path):
    assert foreground_head_of(tmp_path, 4) is None
    write_foreground_head(tmp_path / FOREGROUND_HEAD_FILE, np.arange(4, dtype=np.float32), -0.25)
    head = foreground_head_of(tmp_path, 4)
    np.testing.assert_array_equal(head.weight, np.arange(4))
    assert head.bias == pytest.approx(-0.25)
    with pytest.raises(ArtifactError, match=FOREGROUND_HEAD_FILE):
        foreground_head_of(tmp_path, 8)

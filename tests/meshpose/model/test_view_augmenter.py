"""The shared batch augmentation (meshpose.model.view_augmenter): what each setting does to a batch, and that the
supervised baseline trains with it (paint darkening and zoom included), as the neural-mesh trainer does."""

import numpy as np
import pytest
import torch

from meshpose.model.supervised import ClassifierSettings, train_supervised
from meshpose.model.trainer import TrainConfig
from meshpose.model.view_augmenter import ViewAugmenter


def _views(n=4, size=32):
    """(n, S, S, 3) uint8 light grey boxes on white, with their rotations (n, 3, 3) (identity turned about z)."""
    images = np.full((n, size, size, 3), 255, np.uint8)
    images[:, 8:24, 6:26] = 200
    angles = np.linspace(0.0, np.pi, n)
    R = np.zeros((n, 3, 3), np.float32)
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = (np.cos(angles), -np.sin(angles), np.sin(angles),
                                                                  np.cos(angles), 1.0)
    return images, R


def _config(**kw):
    base = dict(image_size=32, inplane_aug_deg=0.0, zoom_aug=0.0, paint_darken=0.0, color_jitter=0.0,
                background_aug=0.0, device="cpu")
    return TrainConfig(**(base | kw))


def test_everything_off_returns_the_views_and_their_rotations():
    images, R = _views()
    batch = ViewAugmenter(images, _config())(torch.arange(4), torch.from_numpy(R), torch.Generator().manual_seed(0))
    assert batch.images.shape == (4, 3, 32, 32) and batch.zooms is None
    np.testing.assert_allclose(batch.images.permute(0, 2, 3, 1).numpy(), images / 255.0, atol=1e-6)
    np.testing.assert_allclose(batch.rotations.numpy(), R, atol=1e-6)
    assert torch.all(batch.angles == 0)


def test_paint_darkening_darkens_the_object_and_leaves_the_white_background():
    images, R = _views()
    batch = ViewAugmenter(images, _config(paint_darken=1.0))(torch.arange(4), torch.from_numpy(R),
                                                             torch.Generator().manual_seed(0))
    x = batch.images.permute(0, 2, 3, 1).numpy()
    assert np.all(x[:, 12:20, 10:22].mean(axis=(1, 2, 3)) < 200 / 255.0 - 0.01)     # every view darker (p = 1)
    np.testing.assert_allclose(x[:, :4], 1.0)                                         # the background stays white


def test_in_plane_rotation_turns_the_labels_and_zoom_is_returned():
    images, R = _views()
    batch = ViewAugmenter(images, _config(inplane_aug_deg=30.0, zoom_aug=0.2))(
        torch.arange(4), torch.from_numpy(R), torch.Generator().manual_seed(1))
    assert batch.zooms is not None and batch.zooms.shape == (4,)
    assert torch.all((batch.zooms >= 1 / 1.2 - 1e-6) & (batch.zooms <= 1.2 + 1e-6))
    c, s = torch.cos(batch.angles), torch.sin(batch.angles)
    Rz = torch.zeros(4, 3, 3)
    Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1], Rz[:, 2, 2] = c, -s, s, c, 1.0
    torch.testing.assert_close(batch.rotations, Rz @ torch.from_numpy(R), atol=1e-5, rtol=0)


def test_an_augmentation_that_is_off_draws_nothing():
    """Turning the paint darkening on leaves the in-plane draws as they were (the generator's order)."""
    images, R = _views()
    idx, Rt = torch.arange(4), torch.from_numpy(R)
    off = ViewAugmenter(images, _config(inplane_aug_deg=20.0))(idx, Rt, torch.Generator().manual_seed(3))
    on = ViewAugmenter(images, _config(inplane_aug_deg=20.0, paint_darken=0.5))(idx, Rt,
                                                                               torch.Generator().manual_seed(3))
    torch.testing.assert_close(on.angles, off.angles)


@pytest.mark.parametrize("lever", [{"paint_darken": 1.0}, {"zoom_aug": 0.3}])
def test_the_supervised_baseline_trains_with_the_trainers_augmentation(lever):
    """The baseline's classifier changes when the paint darkening or the zoom is turned on (it ignored both)."""
    images, R = _views(n=6)

    def first_weights(**kw):
        model, _ = train_supervised(images, R, _config(epochs=1, batch_size=3, encoder="resnet_tiny", d=8, **kw),
                                    ClassifierSettings(), epochs=1)
        return torch.cat([p.detach().flatten() for p in model.parameters()])

    assert not torch.allclose(first_weights(), first_weights(**lever))

import numpy as np
import pytest
import torch

from meshpose.model.augment import augment_views
from meshpose.model.backgrounds import BackgroundAugmenter, BackgroundBank, foreground_masks, procedural_textures
from meshpose.model.trainer import TrainConfig, train_neural_meshes


def ring_view(size=32):
    """A white view with a red square ring: its white hole is enclosed by the object."""
    image = np.full((size, size, 3), 255, np.uint8)
    image[8:24, 8:24] = (200, 30, 30)
    image[12:20, 12:20] = 255
    return image


def test_foreground_is_everything_but_the_white_connected_to_the_border():
    mask = foreground_masks(ring_view()[None], erode_px=0)[0]
    expected = np.zeros((32, 32), bool)
    expected[8:24, 8:24] = True  # the hole stays foreground: it does not touch the border
    assert np.array_equal(mask, expected)


def test_near_white_counts_as_background_and_erosion_shrinks_the_object():
    image = ring_view()
    image[image == 255] = 240  # a tinted background within the tolerance
    mask = foreground_masks(image[None], tolerance=24, erode_px=1)[0]
    expected = np.zeros((32, 32), bool)
    expected[9:23, 9:23] = True
    assert np.array_equal(mask, expected)
    assert foreground_masks(image[None], tolerance=10, erode_px=0)[0].all()  # 240 is not white at tolerance 10


def test_foreground_masks_rejects_float_images():
    with pytest.raises(ValueError, match="uint8"):
        foreground_masks(np.zeros((1, 8, 8, 3), np.float32))


def test_textures_are_reproducible_varied_and_not_white():
    a, b = procedural_textures(4, 48, seed=1), procedural_textures(4, 48, seed=1)
    assert a.shape == (4, 48, 48, 3) and a.dtype == np.uint8
    assert np.array_equal(a, b)
    assert not np.array_equal(a, procedural_textures(4, 48, seed=2))
    assert all(t.std() > 10 for t in a)  # textured, not flat
    assert (a.min(axis=-1) >= 231).mean() < 0.5  # mostly not background white


def test_bank_crops_and_rejects_small_textures():
    bank = BackgroundBank(procedural_textures(3, 48), crop=32)
    crops = bank.draw(5, torch.Generator().manual_seed(0))
    assert crops.shape == (5, 3, 32, 32) and crops.dtype == torch.float32
    assert 0.0 <= float(crops.min()) and float(crops.max()) <= 1.0
    with pytest.raises(ValueError, match="cannot give"):
        BackgroundBank(procedural_textures(1, 16), crop=32)


def test_augmenter_probability_decides_which_views_get_a_texture():
    images = np.stack([ring_view()] * 64)
    always = BackgroundAugmenter(images, 1.0, num_textures=4)
    alpha, backgrounds = always(torch.arange(64), torch.Generator().manual_seed(0))
    assert alpha.shape == (64, 32, 32) and backgrounds.shape == (64, 3, 32, 32)
    assert not (backgrounds == 1.0).all(dim=(1, 2, 3)).any()
    half = BackgroundAugmenter(images, 0.5, num_textures=4)
    _, backgrounds = half(torch.arange(64), torch.Generator().manual_seed(0))
    white = (backgrounds == 1.0).all(dim=(1, 2, 3)).float().mean().item()
    assert 0.25 < white < 0.75
    with pytest.raises(ValueError, match="probability"):
        BackgroundAugmenter(images, 0.0)


def test_augment_views_composites_behind_the_rotated_object():
    images = torch.rand(2, 3, 32, 32)
    alpha = torch.zeros(2, 32, 32)
    alpha[:, 8:24, 8:24] = 1.0
    backgrounds = torch.zeros(2, 3, 32, 32)
    R = torch.eye(3).expand(2, 3, 3)
    out, _ = augment_views(images, R, torch.zeros(2), alpha=alpha, backgrounds=backgrounds)
    assert torch.equal(out[:, :, 8:24, 8:24], images[:, :, 8:24, 8:24])
    assert float(out[:, :, :8].abs().max()) == 0.0
    # rotated by 45°, the corners the rotation uncovers are background too, not the white fill
    out, _ = augment_views(images, R, torch.full((2,), np.pi / 4), alpha=alpha, backgrounds=backgrounds)
    assert float(out[:, :, 0, 0].abs().max()) == 0.0
    with pytest.raises(ValueError, match="need alpha"):
        augment_views(images, R, torch.zeros(2), backgrounds=backgrounds)
    out, _ = augment_views(images, R, torch.zeros(2), alpha=alpha)  # alpha alone (the paint's masks) changes nothing
    assert torch.equal(out, images)


def test_trainer_feeds_textured_views_to_the_encoder():
    rng = np.random.default_rng(0)
    images = np.stack([ring_view()] * 8)
    R = torch.linalg.qr(torch.from_numpy(rng.normal(size=(8, 3, 3))).float())[0]
    R = R * torch.linalg.det(R)[:, None, None].sign()
    seen = []

    def run(p):
        config = TrainConfig(encoder="resnet_tiny", d=8, image_size=32, epochs=1, batch_size=4, device="cpu",
                             icosphere_subdivisions=1, clutter_bank_size=16, background_aug=p, background_textures=4)
        from meshpose.model.encoder import build_encoder

        encoder = build_encoder("resnet_tiny", d=8, stride=config.resolved_stride())
        hook = encoder.register_forward_pre_hook(lambda m, args: seen.append(args[0].detach().clone()))
        try:
            train_neural_meshes(images, np.zeros(8, np.int64), R.numpy(), config, encoder=encoder)
        finally:
            hook.remove()
        corners = torch.cat(seen)[:, :, 0, 0]
        seen.clear()
        return corners

    assert (run(1.0) < 0.99).any(dim=1).all()  # every view's corner pixel is texture
    assert (run(0.0) > 0.99).all()  # the paper's white views

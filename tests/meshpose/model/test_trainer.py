"""The joint trainer: it learns discriminative vertex features on a toy scene, deterministically."""

import numpy as np
import pytest
import torch

from meshpose.geometry.pose import pascal_pose_to_rotmat
from meshpose.model.neural_mesh import NeuralMeshBank, make_icosphere, sample_vertex_features, vertex_visibility
from meshpose.model.trainer import TrainConfig, extract_features, train_neural_meshes


def toy_poses(n, seed):
    rng = np.random.default_rng(seed)
    R = pascal_pose_to_rotmat(rng.uniform(0, 2 * np.pi, n), rng.uniform(-0.4, 0.8, n), rng.uniform(-0.2, 0.2, n))
    return R.astype(np.float32)


def test_learns_discriminative_vertex_features(colored_sphere_painter):
    size, n_train, n_test = 64, 40, 8
    R = toy_poses(n_train + n_test, seed=1)
    images = colored_sphere_painter(R, size)  # a sphere (r = 0.5) with 320 randomly coloured faces
    config = TrainConfig(encoder="resnet_tiny", image_size=size, epochs=8, batch_size=8, lr=1e-3, seed=0,
                         device="cpu")
    calls = []
    result = train_neural_meshes(images[:n_train], np.zeros(n_train, np.int64), R[:n_train], config,
                                 progress=lambda *a: calls.append(a))
    losses = [h["loss"] for h in result.history]
    assert len(losses) == 8 and losses[-1] < 0.65 * losses[0]
    assert calls[0] == (0, 1, 5) and calls[-1] == (7, 5, 5)
    assert result.history[-1]["lr"] == pytest.approx(1e-3 * config.lr_min_ratio, rel=1e-3)
    assert result.features.shape == (1, 642, 128) and result.vertices.shape == (642, 3)

    # Held-out views: the nearest mesh vertex (by feature) of each visible vertex's image feature.
    feats = extract_features(result.encoder, images[n_train:], batch_size=4)
    assert feats.shape == (n_test, 128, 16, 16) and not result.encoder.training
    vertices, faces = torch.tensor(result.vertices), torch.tensor(result.faces)
    R_test = torch.tensor(R[n_train:])
    uv, _ = result.camera.project(vertices, R_test)
    visible = vertex_visibility(vertices, faces, R_test, result.camera)
    predicted = (sample_vertex_features(feats, uv, result.camera) @ result.features[0].T).argmax(-1)
    unit = vertices / vertices.norm(dim=1, keepdim=True)
    angle = torch.arccos((unit[predicted] * unit[None]).sum(-1).clamp(-1, 1))[visible]
    hit_rate = (angle < 0.3).float().mean().item()
    chance = (1 - np.cos(0.3)) / 2  # share of the sphere within 0.3 rad of a vertex: 2.2 %
    assert hit_rate > 10 * chance, hit_rate


def small_run(azimuths=None, **overrides):
    R = toy_poses(12, seed=2)
    images = np.random.default_rng(0).integers(0, 255, (12, 40, 40, 3)).astype(np.uint8)  # resized to 32
    settings = dict(encoder="resnet_tiny", d=16, image_size=32, epochs=2, batch_size=4, seed=3, device="cpu",
                    icosphere_subdivisions=2, clutter_bank_size=64)
    config = TrainConfig(**{**settings, **overrides})
    return train_neural_meshes(images, np.array([0, 1] * 6), R, config, num_meshes=3, view_azimuths_deg=azimuths)


def test_deterministic_and_untouched_meshes_keep_their_init():
    a, b = small_run(), small_run()
    assert [h["loss"] for h in a.history] == [h["loss"] for h in b.history]
    assert torch.equal(a.features, b.features)
    v, f = make_icosphere(2, 0.55)
    init = NeuralMeshBank(3, v, f, d=16, seed=3).features
    assert torch.equal(a.features[2], init[2])  # mesh 2 has no views
    assert not torch.equal(a.features[0], init[0])
    c = small_run(seed=4)
    assert not torch.equal(a.features, c.features)


def test_front_facing_visibility_path_runs():
    result = small_run(visibility="front_facing", inplane_aug_deg=0.0, lr_schedule="step")
    assert all(np.isfinite(h["loss"]) for h in result.history)
    assert result.history[0]["visible_per_view"] > 50


def test_continues_training_a_given_encoder_and_bank():
    first = small_run()
    R = toy_poses(4, seed=5)
    images = np.full((4, 32, 32, 3), 255, np.uint8)
    config = TrainConfig(encoder="resnet_tiny", d=16, image_size=32, epochs=1, batch_size=4, device="cpu")
    second = train_neural_meshes(images, np.array([2, 2, 2, 2]), R, config, encoder=first.encoder, bank=first.bank)
    assert second.encoder is first.encoder and second.bank is first.bank and second.features.shape == (3, 162, 16)


def test_the_input_tone_reaches_the_encoder_and_its_settings():
    result = small_run(input_tone="log", epochs=1)
    assert result.encoder.tone == "log"
    assert result.model_settings(TrainConfig(), "car", "instance").input_tone == "log"  # the encoder's, not a config's
    assert small_run(epochs=1).encoder.tone == "linear"


def test_the_zoom_augmentation_moves_the_labels_with_the_views(monkeypatch):
    from meshpose.model import trainer

    seen = []
    real = trainer.zoomed_uv

    def spy(uv, zooms, centre):
        seen.append(None if zooms is None else zooms.clone())
        return real(uv, zooms, centre)

    monkeypatch.setattr(trainer, "zoomed_uv", spy)
    result = small_run(zoom_aug=0.2, epochs=1)
    assert all(np.isfinite(h["loss"]) for h in result.history)
    assert seen and all(z is not None and float(z.min()) >= 1 / 1.2 - 1e-6 and float(z.max()) <= 1.2 + 1e-6
                        for z in seen)
    assert len({round(float(v), 6) for z in seen for v in z}) > 1
    seen.clear()
    small_run(epochs=1)
    assert seen and all(z is None for z in seen)  # off by default: the paper's views, its random stream


def test_the_paint_darkening_darkens_the_views_it_draws(monkeypatch):
    from meshpose.model import view_augmenter

    seen = []
    real = view_augmenter.augment_views

    def spy(images, *args, **kwargs):
        seen.append((kwargs.get("paint_ratios"), kwargs.get("alpha")))
        return real(images, *args, **kwargs)

    monkeypatch.setattr(view_augmenter, "augment_views", spy)
    result = small_run(paint_darken=1.0, epochs=1)
    assert all(np.isfinite(h["loss"]) for h in result.history)
    assert seen and all(r is not None and a is not None and float(r.max()) < 1.0 for r, a in seen)
    seen.clear()
    small_run(epochs=1)
    assert seen and all(r is None and a is None for r, a in seen)  # off by default: nothing drawn, no masks


def test_the_far_view_weight_weighs_views_by_their_azimuth_change():
    v, f = make_icosphere(2, 0.55)
    init = NeuralMeshBank(3, v, f, d=16, seed=3).features
    opposite = np.full(12, 180.0)
    silent = small_run(opposite, far_view_weight=0.0, epochs=1)  # every view weighs 0: no mesh moves
    assert torch.equal(silent.features, init) and silent.history[0]["fg_loss"] == 0.0
    plain = small_run(epochs=1)
    assert torch.equal(small_run(opposite, epochs=1).features, plain.features)  # 1 (the default): ignored
    mixed = np.array([0.0, 180.0, 90.0, -45.0] * 3)
    weighed = small_run(mixed, far_view_weight=0.5, epochs=1)
    assert not torch.equal(weighed.features, plain.features)
    with pytest.raises(ValueError, match="view_azimuths_deg"):
        small_run(np.zeros(5), far_view_weight=0.5, epochs=1)


def test_rejects_bad_inputs():
    images = np.zeros((2, 32, 32, 3), np.uint8)
    R = toy_poses(2, 0)
    config = TrainConfig(encoder="resnet_tiny", image_size=32, epochs=0)
    with pytest.raises(ValueError, match="out of range"):
        train_neural_meshes(images, np.array([0, 3]), R, config, num_meshes=2)
    with pytest.raises(ValueError, match="rotations"):
        train_neural_meshes(images, np.array([0, 0]), R[:1], config)
    with pytest.raises(ValueError):
        TrainConfig(unknown_field=1)


def test_encoder_weights_initialise_the_backbone(tmp_path):
    from meshpose.model.resnet import RESNET_BUILDERS

    donor = RESNET_BUILDERS["resnet_tiny"](include_fc=False)
    torch.nn.init.constant_(donor.conv1.weight, 0.125)
    path = tmp_path / "tiny.pth"
    torch.save(donor.state_dict(), path)
    R = toy_poses(4, seed=1)
    images = np.full((4, 32, 32, 3), 200, np.uint8)
    config = TrainConfig(encoder="resnet_tiny", d=16, image_size=32, epochs=0, device="cpu", encoder_weights=str(path))
    result = train_neural_meshes(images, np.zeros(4, np.int64), R, config, num_meshes=1)
    assert torch.equal(result.encoder.backbone.conv1.weight, donor.conv1.weight)
    random = train_neural_meshes(images, np.zeros(4, np.int64), R, config.model_copy(update={"encoder_weights": None}),
                                 num_meshes=1)
    assert not torch.equal(random.encoder.backbone.conv1.weight, donor.conv1.weight)


def test_train_stage_names_a_missing_weights_file(tmp_path):
    from stages.train import Config

    with pytest.raises(ValueError, match="nope.pth"):
        Config(encoder_weights=str(tmp_path / "nope.pth"))
    (tmp_path / "w.pth").write_bytes(b"x")
    assert Config(encoder_weights=str(tmp_path / "w.pth")).encoder_weights.endswith("w.pth")


@pytest.mark.parametrize("mode", ["drop", "twin"])
def test_view_check_finds_the_views_drawn_at_their_twin_pose(colored_sphere_painter, mode):
    """8 of 40 views are drawn turned 180° about up (a Janus flip) but labelled with their nominal pose: after half
    the epochs the check flags those 8 and none of the 32 others (measured margin twin − own 0.025–0.057)."""
    from meshpose.model.view_check import twin_rotations

    n, flipped = 40, 8
    R = toy_poses(n, seed=1)
    drawn = R.copy()
    drawn[:flipped] = twin_rotations(R[:flipped]).numpy()
    labels = R.copy()
    config = TrainConfig(encoder="resnet_tiny", image_size=64, epochs=8, batch_size=8, lr=1e-3, seed=0,
                         device="cpu", view_check=mode)
    result = train_neural_meshes(colored_sphere_painter(drawn, 64), np.zeros(n, np.int64), labels, config)
    assert result.view_flags.tolist() == [True] * flipped + [False] * (n - flipped)
    own, twin = result.view_scores.T
    assert result.view_scores.shape == (n, 2) and np.all(twin[:flipped] > own[:flipped])
    assert np.array_equal(labels, R), "the caller's rotations are never turned"
    seen = [h["views"] for h in result.history]
    assert seen == [40] * 4 + ([32] * 4 if mode == "drop" else [40] * 4)


def test_twin_rotation_is_a_half_turn_about_up():
    from meshpose.model.view_check import twin_rotations

    R = toy_poses(5, seed=4)
    T = twin_rotations(R).numpy()
    assert np.allclose(twin_rotations(T).numpy(), R, atol=1e-6)
    assert np.allclose(np.linalg.det(T), 1.0, atol=1e-5)
    up = np.array([0.0, 0.0, 1.0])
    assert np.allclose(T @ up, R @ up, atol=1e-6)            # the up axis stays where it was
    x = np.array([1.0, 0.0, 0.0])
    assert np.allclose(T @ x, -(R @ x), atol=1e-6)           # front and back swap
    assert TrainConfig().view_check == "none"

"""Encoder Φ: output shape, stride, unit norm, input tone, ImageNet normalisation, backbone weight loading."""

import math

import pytest
import torch

from meshpose.model.encoder import IMAGENET_MEAN, IMAGENET_STD, LOG_TONE_FLOOR, build_encoder, tone_mapped
from meshpose.model.resnet import resnet18, resnet_tiny


@pytest.mark.parametrize("name, size, stride", [("resnet_tiny", 64, 4), ("resnet_tiny", 64, 8),
                                                 ("resnet_tiny", 96, 4), ("resnet18", 64, 8)])
def test_output_shape_stride_and_unit_norm(name, size, stride):
    enc = build_encoder(name, d=24, stride=stride).eval()
    out = enc(torch.rand(2, 3, size, size))
    assert out.shape == (2, 24, size // stride, size // stride)
    assert enc.stride == stride and enc.out_dim == 24
    torch.testing.assert_close(out.norm(dim=1), torch.ones(2, size // stride, size // stride))


def test_imagenet_normalisation_happens_inside():
    enc = build_encoder("resnet_tiny", d=8, stride=8).eval()
    seen = {}
    original = enc.backbone.forward_features

    def spy(x):
        seen["input"] = x
        return original(x)

    enc.backbone.forward_features = spy
    x = torch.rand(1, 3, 32, 32)
    enc(x)
    mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    torch.testing.assert_close(seen["input"], (x - mean) / std)
    assert "pixel_mean" not in enc.state_dict()  # checkpoints hold learned weights only


def test_log_tone_keeps_the_range_and_evens_shading_contrast_across_paint():
    x = torch.tensor([0.0, LOG_TONE_FLOOR, 0.5, 1.0])
    torch.testing.assert_close(tone_mapped(x, "linear"), x)
    y = tone_mapped(x, "log")
    torch.testing.assert_close(y[[0, 1, 3]], torch.tensor([0.0, math.log(2.0) / math.log(21.0), 1.0]))
    assert bool((y.diff() > 0).all())
    # the same lit/shaded ratio (1 : 0.5) on black and on white paint: 0.1× the contrast in linear units,
    # ≥ 0.45× of it in log units (exactly equal only far above the floor)
    black, white = torch.tensor([0.08, 0.04]), torch.tensor([0.92, 0.46])
    assert float(black[0] - black[1]) < 0.1 * float(white[0] - white[1])
    lb, lw = tone_mapped(black, "log"), tone_mapped(white, "log")
    assert float(lb[0] - lb[1]) > 0.45 * float(lw[0] - lw[1])
    with pytest.raises(ValueError, match="input tone"):
        tone_mapped(x, "gamma")


def test_the_encoder_applies_its_tone_before_the_imagenet_normalisation():
    torch.manual_seed(0)
    linear = build_encoder("resnet_tiny", d=8, stride=8).eval()
    log = build_encoder("resnet_tiny", d=8, stride=8, tone="log").eval()
    log.load_state_dict(linear.state_dict())
    assert log.tone == "log" and linear.tone == "linear"
    x = torch.rand(2, 3, 32, 32)
    with torch.no_grad():
        torch.testing.assert_close(log(x), linear(tone_mapped(x, "log")))
        assert not torch.allclose(log(x), linear(x))
    with pytest.raises(ValueError, match="input tone"):
        build_encoder("resnet_tiny", tone="gamma")


def test_bad_stride_and_name():
    with pytest.raises(ValueError, match="stride"):
        build_encoder("resnet_tiny", stride=16)
    with pytest.raises(ValueError, match="resnet_tiny"):
        build_encoder("vgg16")


def test_loads_torchvision_style_weights_ignoring_fc(tmp_path):
    source = resnet18()  # full classifier layout, like torchvision's resnet18-*.pth
    for p in source.parameters():
        torch.nn.init.normal_(p)
    path = tmp_path / "resnet18-imagenet.pth"
    torch.save(source.state_dict(), path)
    enc = build_encoder("resnet18", stride=8, weights=path)
    torch.testing.assert_close(enc.backbone.layer4[1].conv2.weight, source.layer4[1].conv2.weight)
    torch.testing.assert_close(enc.backbone.bn1.running_mean, source.bn1.running_mean)


def test_accepts_dataparallel_prefix_and_wrapped_checkpoint(tmp_path):
    source = resnet_tiny(include_fc=False)
    path = tmp_path / "tiny.pth"
    torch.save({"state_dict": {f"module.{k}": v for k, v in source.state_dict().items()}}, path)
    enc = build_encoder("resnet_tiny", weights=path)
    torch.testing.assert_close(enc.backbone.conv1.weight, source.conv1.weight)


def test_mismatched_weights_error_names_the_file(tmp_path):
    path = tmp_path / "wrong-arch.pth"
    torch.save(resnet_tiny().state_dict(), path)
    with pytest.raises(ValueError, match="wrong-arch.pth") as err:
        build_encoder("resnet18", weights=path)
    assert "shape mismatch" in str(err.value) and "missing" in str(err.value)
    with pytest.raises(FileNotFoundError, match="nope.pth"):
        build_encoder("resnet_tiny", weights=tmp_path / "nope.pth")
    garbage = tmp_path / "garbage.pth"
    garbage.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="garbage.pth"):
        build_encoder("resnet_tiny", weights=garbage)


def test_the_checkpoint_keeps_the_tone_and_an_old_one_reads_as_linear(tmp_path):
    from meshpose.inference.model import load_encoder, save_encoder
    from schemas.model import ModelSettings

    settings = ModelSettings(encoder="resnet_tiny", d=8, stride=8, image_size=32, focal_px=100.0, distance=5.0,
                             icosphere_radius=0.55, icosphere_subdivisions=1, input_tone="log")
    encoder = build_encoder("resnet_tiny", d=8, stride=8, tone="log").eval()
    save_encoder(tmp_path / "encoder.pt", encoder, settings)
    loaded, read = load_encoder(tmp_path / "encoder.pt")
    assert read.input_tone == "log" and loaded.tone == "log"
    x = torch.rand(1, 3, 32, 32)
    with torch.no_grad():
        torch.testing.assert_close(loaded(x), encoder(x))
    old = settings.model_dump()
    del old["input_tone"]
    assert ModelSettings.model_validate(old).input_tone == "linear"


def test_the_supervised_classifier_tones_like_its_encoder_and_keeps_it_on_disk(tmp_path):
    from meshpose.model.supervised import ClassifierSettings, PoseClassifier, load_classifier, save_classifier

    torch.manual_seed(0)
    classes = {"azimuth": 4, "elevation": 2, "theta": 2}
    log = PoseClassifier(build_encoder("resnet_tiny", d=8, stride=8, tone="log"), classes).eval()
    linear = PoseClassifier(build_encoder("resnet_tiny", d=8, stride=8), classes).eval()
    linear.load_state_dict(log.state_dict())
    x = torch.rand(2, 3, 32, 32)
    with torch.no_grad():
        torch.testing.assert_close(log(x)["azimuth"], linear(tone_mapped(x, "log"))["azimuth"])
    settings = ClassifierSettings(azimuth_bins=4, elevation_bins=2, theta_bins=2)
    save_classifier(tmp_path / "classifier.pt", log, settings, "resnet_tiny", 8, 8, 32)
    loaded, _, _ = load_classifier(tmp_path / "classifier.pt")
    assert loaded.tone == "log"

"""Exporter: tiny random diffusers Zero-1-to-3 (kxic/zero123-xl layout) → ONNX folder; the ONNX sampler is
compared step for step with a torch reimplementation of diffusers' community ``pipeline_zero1to3.py`` loop.

Needs the ``export`` extra (diffusers, transformers, safetensors); skipped without it.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

diffusers = pytest.importorskip("diffusers")
transformers = pytest.importorskip("transformers")
safetensors_torch = pytest.importorskip("safetensors.torch")
torch = pytest.importorskip("torch")

from meshpose.backends.zero123 import CLIP_MEAN, CLIP_STD, Zero123OnnxGenerator, pose_vectors  # noqa: E402
from meshpose.backends.zero123_export import ZERO123_DDIM_CONFIG, export_zero123, load_cc_projection  # noqa: E402

STEPS, SCALE = 8, 3.0
DELTAS = np.array([[30.0, 0.0], [-90.0, 15.0], [180.0, -20.0]])


def _save_projection(folder, key="projection"):
    folder.mkdir(parents=True, exist_ok=True)
    g = torch.Generator().manual_seed(3)
    sd = {f"{key}.weight": torch.randn(768, 772, generator=g) * 0.03,
          f"{key}.bias": torch.randn(768, generator=g) * 0.1}
    sd[f"{key}.weight"][:, 768:] *= 20.0  # the pose must matter in the tiny model
    safetensors_torch.save_file(sd, str(folder / "diffusion_pytorch_model.safetensors"))
    (folder / "config.json").write_text(json.dumps({"_class_name": "CCProjection", "in_channel": 772,
                                                    "out_channel": 768}))
    return sd


@pytest.fixture(scope="module")
def diffusers_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("zero123_diffusers")
    torch.manual_seed(0)
    unet = diffusers.UNet2DConditionModel(
        sample_size=32, in_channels=8, out_channels=4, layers_per_block=1, block_out_channels=(32, 64),
        down_block_types=("CrossAttnDownBlock2D", "DownBlock2D"), up_block_types=("UpBlock2D", "CrossAttnUpBlock2D"),
        cross_attention_dim=768, attention_head_dim=8, norm_num_groups=8,
    )
    unet.save_pretrained(str(root / "unet"))
    vae = diffusers.AutoencoderKL(
        in_channels=3, out_channels=3, down_block_types=("DownEncoderBlock2D",) * 4,
        up_block_types=("UpDecoderBlock2D",) * 4, block_out_channels=(8, 16, 16, 16), latent_channels=4,
        layers_per_block=1, norm_num_groups=8, sample_size=256,
    )
    vae.save_pretrained(str(root / "vae"))
    cfg = transformers.CLIPVisionConfig(hidden_size=32, intermediate_size=37, num_hidden_layers=2,
                                        num_attention_heads=4, image_size=224, patch_size=32, projection_dim=768)
    transformers.CLIPVisionModelWithProjection(cfg).save_pretrained(str(root / "image_encoder"))
    _save_projection(root / "cc_projection")
    diffusers.DDIMScheduler(**{k: v for k, v in ZERO123_DDIM_CONFIG.items() if not k.startswith("_")}).save_pretrained(
        str(root / "scheduler"))
    return root


@pytest.fixture(scope="module")
def onnx_dir(diffusers_dir, tmp_path_factory):
    return export_zero123(diffusers_dir, tmp_path_factory.mktemp("zero123_onnx"))


def _crop():
    crop = np.full((256, 256, 3), 255, np.uint8)
    crop[60:200, 50:210] = (180, 60, 40)
    crop[100:150, 90:170] = (20, 140, 220)
    return crop


@torch.no_grad()
def torch_reference(src, crop, deltas, seed):
    """The pipeline_zero1to3.py flow in torch (kornia's resize = F.interpolate bicubic, align_corners=True)."""
    clip = transformers.CLIPVisionModelWithProjection.from_pretrained(str(src / "image_encoder")).eval()
    vae = diffusers.AutoencoderKL.from_pretrained(str(src / "vae")).eval()
    unet = diffusers.UNet2DConditionModel.from_pretrained(str(src / "unet")).eval()
    proj = load_cc_projection(src).eval()
    sched = diffusers.DDIMScheduler.from_pretrained(str(src), subfolder="scheduler")
    m = len(deltas)
    x = torch.from_numpy(crop).permute(2, 0, 1)[None].float() / 127.5 - 1.0
    c = torch.nn.functional.interpolate(x, (224, 224), mode="bicubic", align_corners=True, antialias=False)
    c = ((c + 1) / 2 - torch.from_numpy(CLIP_MEAN)[:, None, None]) / torch.from_numpy(CLIP_STD)[:, None, None]
    emb = clip(c).image_embeds[:, None]  # [1,1,768]
    d = torch.from_numpy(deltas).float()
    polar, az = -d[:, 1:2], d[:, 0:1]  # pipeline pose = [polar°, azimuth°, radius], polar = −Δel
    pose = torch.cat([torch.deg2rad(polar), torch.sin(torch.deg2rad(az)), torch.cos(torch.deg2rad(az)),
                      torch.zeros_like(az)], dim=-1)[:, None]
    prompt = proj(torch.cat([emb.repeat(m, 1, 1), pose], dim=-1))
    prompt = torch.cat([torch.zeros_like(prompt), prompt])
    img_lat = vae.encode(x).latent_dist.mode().repeat(m, 1, 1, 1)  # not scaled by 0.18215
    img_lat = torch.cat([torch.zeros_like(img_lat), img_lat])
    latents = torch.from_numpy(np.random.default_rng(seed).standard_normal((m, 4, 32, 32), dtype=np.float32))
    latents = latents * sched.init_noise_sigma
    sched.set_timesteps(STEPS)
    trace = []
    for t in sched.timesteps:
        inp = sched.scale_model_input(torch.cat([latents] * 2), t)
        inp = torch.cat([inp, img_lat], dim=1)
        eps = unet(inp, t, encoder_hidden_states=prompt).sample
        e_u, e_c = eps.chunk(2)
        latents = sched.step(e_u + SCALE * (e_c - e_u), t, latents, eta=0.0).prev_sample
        trace.append(latents.numpy().copy())
    img = vae.decode(latents / vae.config.scaling_factor).sample
    img = ((img / 2 + 0.5).clamp(0, 1) * 255).round().to(torch.uint8).permute(0, 2, 3, 1).numpy()
    return trace, img


def test_export_writes_the_contract(onnx_dir):
    gen = Zero123OnnxGenerator(onnx_dir, steps=2)  # validates names/ranks of every file
    assert gen.vae_output == "latent_parameters"
    assert gen.timestep_dtype == np.int64
    unet_in = {i.name: i.shape for i in gen.sessions["unet/model.onnx"].get_inputs()}
    assert unet_in["sample"][1:] == [8, 32, 32] and unet_in["encoder_hidden_states"][1:] == [1, 768]


def test_every_model_went_through_the_dynamo_exporter(onnx_dir):
    """With onnxscript (the export extra) no model falls back to TorchScript; export.json says so."""
    pytest.importorskip("onnxscript")
    record = json.loads((onnx_dir / "export.json").read_text())
    assert record["exporters"] == {name: "dynamo" for name in ("image_encoder", "cc_projection", "vae_encoder",
                                                               "vae_decoder", "unet")}
    assert record["opset"] >= 18


def test_onnx_sampler_matches_torch_step_for_step(diffusers_dir, onnx_dir):
    gen = Zero123OnnxGenerator(onnx_dir, steps=STEPS, guidance_scale=SCALE)
    ref_trace, ref_img = torch_reference(diffusers_dir, _crop(), DELTAS, seed=11)
    trace = []
    embeds, lat = gen.encode_image(_crop())
    cond = gen.project(embeds, pose_vectors(DELTAS))
    latents = gen.denoise(lat, cond, gen.initial_noise(len(DELTAS), (32, 32), 11),
                          callback=lambda i, t, x: trace.append(x.copy()))
    assert len(trace) == len(ref_trace) == STEPS
    for i, (a, b) in enumerate(zip(trace, ref_trace, strict=True)):
        err = np.abs(a - b).max() / max(np.abs(b).max(), 1e-6)
        assert err < 1e-3, f"step {i}: relative error {err}"
    img = gen.decode(latents)
    assert np.abs(img.astype(int) - ref_img.astype(int)).max() <= 2
    # end to end through generate(): same images
    np.testing.assert_array_equal(gen.generate(_crop(), DELTAS, seed=11), img)
    # and the views do depend on the pose
    assert np.abs(img[0].astype(int) - img[1].astype(int)).mean() > 0.5


@pytest.mark.parametrize("sub,key", [("cc_projection", "projection"), ("clip_camera_projection", "proj")])
def test_load_cc_projection_layouts(tmp_path, sub, key):
    sd = _save_projection(tmp_path / sub, key)
    lin = load_cc_projection(tmp_path)
    assert (lin.in_features, lin.out_features) == (772, 768)
    torch.testing.assert_close(lin.weight.data, sd[f"{key}.weight"])
    torch.testing.assert_close(lin.bias.data, sd[f"{key}.bias"])


def test_missing_projection(tmp_path):
    with pytest.raises(FileNotFoundError, match="cc_projection"):
        load_cc_projection(tmp_path)

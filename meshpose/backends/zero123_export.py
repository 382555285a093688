"""Export a diffusers-format Zero-1-to-3 (kxic/zero123-xl layout) to the ONNX folder of ``zero123.py``.

Input folder: ``unet/`` (UNet2DConditionModel, in_channels 8), ``vae/`` (AutoencoderKL), ``image_encoder/``
(CLIPVisionModelWithProjection), ``cc_projection/`` or ``clip_camera_projection/`` (a Linear(772, 768) saved as a
diffusers model: any weight (768, 772) + bias (768) in its state dict), ``scheduler/scheduler_config.json``
(copied; Zero-1-to-3's DDIM config written when absent).

Needs the ``export`` extra (diffusers, transformers, safetensors, onnx) — imported lazily.
The UNet is exported with an int64 [B] ``timestep``; the VAE encoder returns ``latent_parameters`` [B,8,h,w]
(mean ++ logvar). torch's dynamo exporter writes each model when onnxscript is installed (the ``export`` extra),
its weights as external data (``model.onnx.data``) beside ``model.onnx``, since the real UNet is above
protobuf's 2 GB; the TorchScript fallback does so only above 2 GB. ``export.json`` says which wrote each model.

    python -m meshpose.backends.zero123_export --from DIFFUSERS_DIR --to ONNX_DIR
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

from meshpose.backends.onnx_export import DYNAMO_MIN_OPSET, export_onnx, written_opset

__all__ = ["export_zero123", "load_cc_projection", "main", "ZERO123_DDIM_CONFIG"]

ZERO123_DDIM_CONFIG = {
    "_class_name": "DDIMScheduler",
    "beta_end": 0.012,
    "beta_schedule": "scaled_linear",
    "beta_start": 0.00085,
    "clip_sample": False,
    "num_train_timesteps": 1000,
    "prediction_type": "epsilon",
    "set_alpha_to_one": False,
    "steps_offset": 1,
    "trained_betas": None,
}


def _load_state_dict(folder: Path) -> dict:
    import torch

    for name in ("diffusion_pytorch_model.safetensors", "model.safetensors"):
        if (folder / name).is_file():
            from safetensors.torch import load_file

            return load_file(str(folder / name))
    for name in ("diffusion_pytorch_model.bin", "pytorch_model.bin"):
        if (folder / name).is_file():
            return torch.load(str(folder / name), map_location="cpu", weights_only=True)
    raise FileNotFoundError(f"{folder}: no diffusion_pytorch_model.safetensors/.bin weights")


def load_cc_projection(diffusers_dir: str | Path):
    """The camera projection as ``torch.nn.Linear(772, 768)`` from ``cc_projection/`` or
    ``clip_camera_projection/`` (key names differ between conversions: projection.*, proj.*)."""
    import torch

    root = Path(diffusers_dir)
    for sub in ("cc_projection", "clip_camera_projection"):
        if (root / sub).is_dir():
            sd = _load_state_dict(root / sub)
            break
    else:
        raise FileNotFoundError(f"{root}: missing cc_projection/ or clip_camera_projection/")
    weights = [k for k, v in sd.items() if v.ndim == 2]
    if len(weights) != 1:
        raise ValueError(f"{root}: camera projection should hold one Linear, found weights {weights}")
    w = sd[weights[0]]
    bias_key = weights[0][: -len("weight")] + "bias"
    out_f, in_f = w.shape
    lin = torch.nn.Linear(in_f, out_f, bias=bias_key in sd)
    with torch.no_grad():
        lin.weight.copy_(w.float())
        if bias_key in sd:
            lin.bias.copy_(sd[bias_key].float())
    return lin


def export_zero123(diffusers_dir: str | Path, onnx_dir: str | Path, opset: int = DYNAMO_MIN_OPSET) -> Path:
    """Write ``onnx_dir`` (the folder contract of :mod:`meshpose.backends.zero123`) from ``diffusers_dir``, and
    ``export.json``: which exporter wrote each model (:func:`meshpose.backends.onnx_export.export_onnx`)."""
    import torch
    from diffusers import AutoencoderKL, UNet2DConditionModel
    from transformers import CLIPVisionModelWithProjection

    src, dst = Path(diffusers_dir), Path(onnx_dir)
    for sub in ("unet", "vae", "image_encoder"):
        if not (src / sub).is_dir():
            raise FileNotFoundError(f"{src}: missing {sub}/")
    dst.mkdir(parents=True, exist_ok=True)

    class ImageEncoder(torch.nn.Module):
        def __init__(self, clip):
            super().__init__()
            self.clip = clip

        def forward(self, pixel_values):
            return self.clip(pixel_values=pixel_values).image_embeds

    class VaeEncoder(torch.nn.Module):
        def __init__(self, vae):
            super().__init__()
            self.vae = vae

        def forward(self, sample):
            return self.vae.encode(sample).latent_dist.parameters

    class VaeDecoder(torch.nn.Module):
        def __init__(self, vae):
            super().__init__()
            self.vae = vae

        def forward(self, latent_sample):
            return self.vae.decode(latent_sample).sample

    class Unet(torch.nn.Module):
        def __init__(self, unet):
            super().__init__()
            self.unet = unet

        def forward(self, sample, timestep, encoder_hidden_states):
            return self.unet(sample, timestep, encoder_hidden_states=encoder_hidden_states, return_dict=False)[0]

    exporters: dict[str, str] = {}
    opsets: set[int] = set()

    def _export(module, args, path: Path, inputs, outputs, dynamic_axes, opset):
        exporters[path.parent.name] = export_onnx(module, args, path, inputs, outputs, dynamic_axes, opset,
                                                  external_data=True)
        opsets.add(written_opset(opset, exporters[path.parent.name]))

    clip = CLIPVisionModelWithProjection.from_pretrained(str(src / "image_encoder")).float().eval()
    size = clip.config.image_size
    _export(ImageEncoder(clip), (torch.randn(1, 3, size, size),), dst / "image_encoder/model.onnx",
            ["pixel_values"], ["image_embeds"], {"pixel_values": {0: "B"}, "image_embeds": {0: "B"}}, opset)
    del clip

    proj = load_cc_projection(src).eval()
    _export(proj, (torch.randn(2, 1, proj.in_features),), dst / "cc_projection/model.onnx", ["embeds_and_pose"],
            ["encoder_hidden_states"], {"embeds_and_pose": {0: "B"}, "encoder_hidden_states": {0: "B"}}, opset)

    vae = AutoencoderKL.from_pretrained(str(src / "vae")).float().eval()
    img = 256  # the folder contract: 256×256 images, latents 32×32 (spatial dims fixed in the export)
    down = 2 ** (len(vae.config.block_out_channels) - 1)
    lat_ch = vae.config.latent_channels
    _export(VaeEncoder(vae), (torch.randn(1, 3, img, img),), dst / "vae_encoder/model.onnx", ["sample"],
            ["latent_parameters"], {"sample": {0: "B"}, "latent_parameters": {0: "B"}}, opset)
    _export(VaeDecoder(vae), (torch.randn(1, lat_ch, img // down, img // down),), dst / "vae_decoder/model.onnx",
            ["latent_sample"], ["sample"], {"latent_sample": {0: "B"}, "sample": {0: "B"}}, opset)
    del vae

    unet = UNet2DConditionModel.from_pretrained(str(src / "unet")).float().eval()
    if unet.config.in_channels != 2 * lat_ch:
        raise ValueError(f"{src}/unet: in_channels {unet.config.in_channels}, expected {2 * lat_ch} (Zero-1-to-3)")
    b, hw = 2, img // down
    args = (torch.randn(b, unet.config.in_channels, hw, hw), torch.full((b,), 981, dtype=torch.int64),
            torch.randn(b, 1, unet.config.cross_attention_dim))
    _export(Unet(unet), args, dst / "unet/model.onnx", ["sample", "timestep", "encoder_hidden_states"],
            ["out_sample"], {"sample": {0: "B"}, "timestep": {0: "B"}, "encoder_hidden_states": {0: "B"},
                             "out_sample": {0: "B"}}, opset)
    del unet

    (dst / "scheduler").mkdir(parents=True, exist_ok=True)
    sched = src / "scheduler/scheduler_config.json"
    if sched.is_file():
        shutil.copyfile(sched, dst / "scheduler/scheduler_config.json")
    else:
        (dst / "scheduler/scheduler_config.json").write_text(json.dumps(ZERO123_DDIM_CONFIG, indent=2))
    # the opset written (dynamo raises the one asked for to DYNAMO_MIN_OPSET), the lowest when exporters differ
    (dst / "export.json").write_text(json.dumps({"exporters": exporters, "opset": min(opsets)}, indent=2) + "\n")
    return dst


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description="Export a diffusers Zero-1-to-3 folder to the ONNX folder contract.")
    p.add_argument("--from", dest="src", required=True, type=Path, help="diffusers folder (kxic/zero123-xl layout)")
    p.add_argument("--to", dest="dst", required=True, type=Path, help="output ONNX folder")
    p.add_argument("--opset", type=int, default=DYNAMO_MIN_OPSET)
    a = p.parse_args(argv)
    print(export_zero123(a.src, a.dst, a.opset))


if __name__ == "__main__":
    main()

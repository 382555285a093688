"""The feature extractor Φ: ResNet backbone + NeMo-style upsampling decoder → unit-norm d-dim feature maps.

Decoder (NeMo ``ResNetExt`` style): the stride-32 output is reduced by a 1×1 conv-BN-ReLU, then repeatedly
upsampled 2× (bilinear), concatenated with the backbone output of the same stride (skip) and passed through
conv3×3-BN-ReLU ×2, down to stride 8 (skips at 16, 8) or stride 4 (skips at 16, 8, 4). A 1×1 conv (a per-cell
Linear) maps to ``d`` channels and the result is L2-normalised over channels.

Input: images (B, 3, S, S) float in [0, 1], RGB; the input tone (:func:`tone_mapped`) and the ImageNet
normalisation happen inside, so every caller — training, the search, the ONNX export — feeds the same thing.
Output: (B, d, S/stride, S/stride) float32, unit norm over d (sizes round up when S is not a multiple of 32).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import get_args

import torch
import torch.nn.functional as F
from torch import nn

from meshpose.model.resnet import RESNET_BUILDERS, ResNet
from schemas.model import InputTone

__all__ = ["IMAGENET_MEAN", "IMAGENET_STD", "INPUT_TONES", "InputTone", "DoubleConv", "MeshPoseEncoder",
           "build_encoder", "load_backbone_weights", "tone_mapped"]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
_MIN_DECODER_WIDTH = 32
INPUT_TONES: tuple[str, ...] = get_args(InputTone)
# The log tone's floor: 0.05 of full scale (13 of 255 grey levels) bounds the gain on the darkest pixels at
# 1/(0.05·ln 21) ≈ 6.6× that of linear, so sensor noise in black paint is not blown up without limit.
LOG_TONE_FLOOR = 0.05


def tone_mapped(images: torch.Tensor, tone: InputTone) -> torch.Tensor:
    """(B, 3, S, S) float [0, 1] → the same shape in [0, 1], per pixel and channel.

    'linear': unchanged. 'log': ln(1 + x/ε)/ln(1 + 1/ε) with ε = :data:`LOG_TONE_FLOOR`: a pixel's value is its
    albedo times its shading, so in log units the shading's contrast (the lit roof against the dark sides) is
    nearly the same on black paint as on white, where linear units shrink it with the albedo."""
    if tone == "linear":
        return images
    if tone == "log":
        return torch.log1p(images / LOG_TONE_FLOOR) / math.log1p(1.0 / LOG_TONE_FLOOR)
    raise ValueError(f"input tone must be one of {INPUT_TONES}, got {tone!r}")


class DoubleConv(nn.Sequential):
    """(conv3×3 → BN → ReLU) × 2, spatial size kept."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__(
            nn.Conv2d(in_channels, out_channels, 3, padding=1, bias=False),
            nn.BatchNorm2d(out_channels),
            nn.ReLU(inplace=True),
            nn.Conv2d(out_channels, out_channels, 3, padding=1, bias=False),
            nn.BatchNorm2d(out_channels),
            nn.ReLU(inplace=True),
        )


class MeshPoseEncoder(nn.Module):
    """Backbone + upsampling decoder + 1×1 head, L2-normalised.

    Attributes:
        name: backbone name ('resnet18' | 'resnet50' | 'resnet_tiny').
        tone: the input tone applied before the ImageNet normalisation (:func:`tone_mapped`).
        out_dim: d, channels of the output.
        stride: output stride in image pixels (4 or 8).
        backbone: the :class:`~meshpose.model.resnet.ResNet` (torchvision parameter names, no ``fc``).
    """

    def __init__(self, backbone: ResNet, name: str, d: int = 128, stride: int = 8, tone: InputTone = "linear"):
        super().__init__()
        if stride not in (4, 8):
            raise ValueError(f"stride must be 4 or 8, got {stride}")
        if tone not in INPUT_TONES:
            raise ValueError(f"input tone must be one of {INPUT_TONES}, got {tone!r}")
        self.name, self.out_dim, self.stride, self.tone = name, int(d), int(stride), tone
        self.backbone = backbone
        self.register_buffer("pixel_mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("pixel_std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

        c1, c2, c3, c4 = backbone.stage_channels
        w1, w2, w3, _ = (max(w, _MIN_DECODER_WIDTH) for w in backbone.stage_widths)
        skips = [(c3, w3), (c2, w2)] + ([(c1, w1)] if stride == 4 else [])
        self.lateral = nn.Sequential(nn.Conv2d(c4, w3, 1, bias=False), nn.BatchNorm2d(w3), nn.ReLU(inplace=True))
        blocks, prev = [], w3
        for skip_channels, width in skips:
            blocks.append(DoubleConv(prev + skip_channels, width))
            prev = width
        self.up_blocks = nn.ModuleList(blocks)
        self.head = nn.Conv2d(prev, self.out_dim, 1)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """images (B, 3, S, S) float in [0, 1] → features (B, d, ⌈S/stride⌉, ⌈S/stride⌉), unit norm over d."""
        if images.dim() != 4 or images.shape[1] != 3:
            raise ValueError(f"images must be (B, 3, S, S), got {tuple(images.shape)}")
        x = (tone_mapped(images, self.tone) - self.pixel_mean) / self.pixel_std
        c1, c2, c3, c4 = self.backbone.forward_features(x)
        y = self.lateral(c4)
        for block, skip in zip(self.up_blocks, (c3, c2, c1)[: len(self.up_blocks)], strict=True):
            y = F.interpolate(y, size=skip.shape[-2:], mode="bilinear", align_corners=False)
            y = block(torch.cat([y, skip], dim=1))
        return F.normalize(self.head(y), p=2, dim=1)


def _extract_state_dict(obj, path: Path) -> dict[str, torch.Tensor]:
    """Accept a bare state dict or a checkpoint wrapping one under 'state_dict' / 'model'."""
    if isinstance(obj, dict):
        for key in ("state_dict", "model"):
            if key in obj and isinstance(obj[key], dict):
                obj = obj[key]
                break
    if not isinstance(obj, dict) or not all(isinstance(v, torch.Tensor) for v in obj.values()):
        raise ValueError(f"{path}: not a state dict of tensors (got {type(obj).__name__})")
    return obj


def load_backbone_weights(backbone: ResNet, path: str | Path) -> None:
    """Load a torchvision-layout ResNet state dict into ``backbone`` in place.

    Args:
        backbone: a ResNet built with ``include_fc=False``.
        path: a ``.pth`` file readable by ``torch.load(weights_only=True)``; a leading ``module.`` (DataParallel)
            is stripped and ``fc.*`` keys are ignored.
    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: the keys or shapes do not match the backbone; the message names the file and the first
            missing / unexpected / mismatched keys.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"backbone weights file not found: {path}")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # unpickling errors come in many types
        raise ValueError(f"{path}: cannot be read as torch weights ({exc})") from exc
    state = _extract_state_dict(obj, path)
    state = {(k[len("module."):] if k.startswith("module.") else k): v for k, v in state.items()}
    state = {k: v for k, v in state.items() if not k.startswith("fc.")}
    expected = backbone.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    mismatched = sorted(k for k in set(expected) & set(state) if tuple(expected[k].shape) != tuple(state[k].shape))
    if missing or unexpected or mismatched:
        def head(keys):
            return ", ".join(keys[:5]) + (f", … ({len(keys)} in all)" if len(keys) > 5 else "")

        parts = [f"{label}: {head(keys)}" for label, keys in
                 (("missing", missing), ("unexpected", unexpected), ("shape mismatch", mismatched)) if keys]
        raise ValueError(f"{path}: weights do not fit this backbone ({'; '.join(parts)})")
    backbone.load_state_dict(state, strict=True)


def build_encoder(name: str, d: int = 128, stride: int = 8, weights: str | Path | None = None,
                  tone: InputTone = "linear") -> MeshPoseEncoder:
    """Build Φ.

    Args:
        name: 'resnet18' | 'resnet50' | 'resnet_tiny'.
        d: feature dimension (NeMo: 128).
        stride: output stride, 8 (default) or 4 (for images ≤ 128 px).
        weights: optional path to a torchvision ImageNet state dict for the backbone (see
            :func:`load_backbone_weights`); the decoder and head always start random.
        tone: the input tone (:func:`tone_mapped`); 'linear' = the paper's input.
    Returns:
        :class:`MeshPoseEncoder` mapping (B, 3, S, S) in [0, 1] → (B, d, S/stride, S/stride), unit norm over d.
    """
    if name not in RESNET_BUILDERS:
        raise ValueError(f"unknown encoder {name!r}; choose one of {sorted(RESNET_BUILDERS)}")
    backbone = RESNET_BUILDERS[name](include_fc=False)
    if weights is not None:
        load_backbone_weights(backbone, weights)
    return MeshPoseEncoder(backbone, name=name, d=d, stride=stride, tone=tone)

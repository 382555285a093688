"""Upscalers for the superres stage: ``lanczos`` (OpenCV) and ``esrgan_onnx`` (Real-ESRGAN exported to ONNX).

An upscaler is a callable ``(N, H, W, 3) uint8 RGB -> (N, s·H, s·W, 3) uint8 RGB`` with ``s = scale``.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

__all__ = ["build_upscaler", "UPSCALERS", "LanczosUpscaler", "EsrganOnnxUpscaler", "tile_windows",
           "UpscalerSettings", "upscaler_from_settings"]

Upscaler = Callable[[np.ndarray], np.ndarray]


def _check_batch(images: np.ndarray) -> np.ndarray:
    images = np.asarray(images)
    if images.ndim != 4 or images.shape[3] != 3 or images.dtype != np.uint8:
        raise ValueError(f"upscaler: images must be (N,H,W,3) uint8 RGB, got {images.shape} {images.dtype}")
    return images


class LanczosUpscaler:
    """``cv2.resize`` with ``INTER_LANCZOS4`` to (s·H, s·W)."""

    def __init__(self, scale: int):
        if int(scale) < 1:
            raise ValueError(f"lanczos: scale must be >= 1, got {scale}")
        self.scale = int(scale)

    def __call__(self, images: np.ndarray) -> np.ndarray:
        images = _check_batch(images)
        n, h, w, _ = images.shape
        out = np.empty((n, h * self.scale, w * self.scale, 3), np.uint8)
        for i in range(n):
            out[i] = cv2.resize(images[i], (w * self.scale, h * self.scale), interpolation=cv2.INTER_LANCZOS4)
        return out


def tile_windows(length: int, core: int, window: int) -> list[tuple[int, int, int]]:
    """Tiles along one axis of ``length`` px: (core_start, core_stop, window_start).

    Cores of ``core`` px cover [0, length); each window [window_start, window_start + window) contains its core
    and lies inside [0, length) (needs ``window <= length``): it starts ``(window − core) / 2`` before the core
    when possible and is shifted inwards at the image edges, so the model always sees real context.
    """
    pad = (window - core) // 2
    tiles = []
    for start in range(0, length, core):
        stop = min(start + core, length)
        ws = min(max(start - pad, 0), length - window)
        tiles.append((start, stop, ws))
    return tiles


class EsrganOnnxUpscaler:
    """Real-ESRGAN ONNX: NCHW RGB float in [0, 1] → NCHW RGB at the model's scale.

    Input/output names, the model's scale (from fixed shapes, else a probe run) and any fixed input size are read
    from the session. The image is tiled (``tile_pad`` px of context around each tile, Real-ESRGAN's scheme)
    when the model's spatial input is fixed or the image exceeds ``tile_size``; a fixed input larger than the
    image is reached by edge-replicate padding, cropped off afterwards. When the requested ``scale`` differs
    from the model's, the output is resized with Lanczos, like Real-ESRGAN's ``--outscale``. Output is clipped
    to [0, 1] and rounded to uint8.
    """

    def __init__(
        self,
        scale: int,
        model_path: str | Path,
        tile_size: int = 512,
        tile_pad: int = 10,
        providers=None,
        batch_size: int = 8,
    ):
        from .onnx_session import open_onnx_session

        self.session = open_onnx_session(model_path, {}, {}, providers)
        inputs, outputs = self.session.get_inputs(), self.session.get_outputs()
        if len(inputs) != 1 or len(outputs) < 1:
            raise ValueError(f"esrgan_onnx: {model_path}: expected 1 input and >= 1 output, got "
                             f"{[i.name for i in inputs]} -> {[o.name for o in outputs]}")
        self.input_name, self.output_name = inputs[0].name, outputs[0].name
        shape = inputs[0].shape
        if len(shape) != 4 or (isinstance(shape[1], int) and shape[1] != 3):
            raise ValueError(f"esrgan_onnx: {model_path}: input '{self.input_name}' must be NCHW RGB, shape {shape}")
        self.dtype = np.float16 if inputs[0].type == "tensor(float16)" else np.float32
        fixed = [d if isinstance(d, int) and d > 0 else None for d in shape[2:]]
        self.fixed_hw = tuple(fixed) if all(fixed) else None
        self.fixed_batch = shape[0] if isinstance(shape[0], int) and shape[0] > 0 else None
        self.scale = int(scale)
        self.tile_size, self.tile_pad, self.batch_size = int(tile_size), int(tile_pad), max(1, int(batch_size))
        self.model_scale = self._infer_scale(outputs[0].shape)
        if self.fixed_hw is not None and min(self.fixed_hw) <= 2 * self.tile_pad:
            raise ValueError(f"esrgan_onnx: fixed input {self.fixed_hw} too small for tile_pad {self.tile_pad}")

    def _infer_scale(self, out_shape) -> int:
        if self.fixed_hw is not None and len(out_shape) == 4 and all(isinstance(d, int) for d in out_shape[2:]):
            ratio = out_shape[2] / self.fixed_hw[0]
        else:
            probe_hw = self.fixed_hw or (32, 32)
            probe = np.zeros((self.fixed_batch or 1, 3, *probe_hw), self.dtype)
            out = self._run(probe)
            ratio = out.shape[2] / probe_hw[0]
        if ratio < 1 or abs(ratio - round(ratio)) > 1e-6:
            raise ValueError(f"esrgan_onnx: model scale {ratio} is not a positive integer")
        return int(round(ratio))

    def _run(self, x: np.ndarray) -> np.ndarray:
        """(B, 3, h, w) → (B, 3, s·h, s·w) float32, splitting by the fixed batch size if the model has one."""
        if self.fixed_batch is None:
            return self.session.run([self.output_name], {self.input_name: x.astype(self.dtype)})[0].astype(np.float32)
        outs = []
        for i in range(0, x.shape[0], self.fixed_batch):
            chunk = x[i : i + self.fixed_batch]
            n = chunk.shape[0]
            if n < self.fixed_batch:
                chunk = np.concatenate([chunk, np.repeat(chunk[-1:], self.fixed_batch - n, axis=0)])
            outs.append(self.session.run([self.output_name], {self.input_name: chunk.astype(self.dtype)})[0][:n])
        return np.concatenate(outs).astype(np.float32)

    def _needs_tiling(self, h: int, w: int) -> bool:
        if self.fixed_hw is not None:
            return (h, w) != self.fixed_hw
        return self.tile_size > 0 and max(h, w) > self.tile_size

    def _upscale_tiled(self, x: np.ndarray) -> np.ndarray:
        """(3, H, W) float → (3, sH, sW) float32 tile by tile."""
        s, pad = self.model_scale, self.tile_pad
        _, h, w = x.shape
        if self.fixed_hw is not None:
            win_h, win_w = self.fixed_hw
        else:
            win_h = win_w = self.tile_size + 2 * pad
        # A window larger than the image: replicate the edge, crop the output afterwards.
        ph, pw = max(win_h - h, 0), max(win_w - w, 0)
        if ph or pw:
            x = np.pad(x, ((0, 0), (0, ph), (0, pw)), mode="edge")
        hp, wp = x.shape[1:]
        out = np.zeros((3, hp * s, wp * s), np.float32)
        rows = tile_windows(hp, win_h - 2 * pad, win_h)
        cols = tile_windows(wp, win_w - 2 * pad, win_w)
        jobs = [(r, c) for r in rows for c in cols]
        for i in range(0, len(jobs), self.batch_size):
            chunk = jobs[i : i + self.batch_size]
            batch = np.stack([x[:, r[2] : r[2] + win_h, c[2] : c[2] + win_w] for r, c in chunk])
            res = self._run(batch)
            for (r, c), y in zip(chunk, res, strict=True):
                r0, r1, c0, c1 = (r[0] - r[2]) * s, (r[1] - r[2]) * s, (c[0] - c[2]) * s, (c[1] - c[2]) * s
                out[:, r[0] * s : r[1] * s, c[0] * s : c[1] * s] = y[:, r0:r1, c0:c1]
        return out[:, : h * s, : w * s]

    def upscale_float(self, images: np.ndarray) -> np.ndarray:
        """(N, H, W, 3) uint8 → (N, 3, mH, mW) float32 model output (m = model scale), unclipped."""
        images = _check_batch(images)
        x = images.astype(np.float32).transpose(0, 3, 1, 2) / 255.0
        n, _, h, w = x.shape
        if not self._needs_tiling(h, w):
            return np.concatenate([self._run(x[i : i + self.batch_size]) for i in range(0, n, self.batch_size)])
        return np.stack([self._upscale_tiled(x[i]) for i in range(n)])

    def __call__(self, images: np.ndarray) -> np.ndarray:
        images = _check_batch(images)
        n, h, w, _ = images.shape
        y = self.upscale_float(images)
        out = (np.clip(y, 0.0, 1.0) * 255.0).round().astype(np.uint8).transpose(0, 2, 3, 1)
        if self.model_scale != self.scale:
            size = (w * self.scale, h * self.scale)
            out = np.stack([cv2.resize(o, size, interpolation=cv2.INTER_LANCZOS4) for o in out])
        return np.ascontiguousarray(out)


UPSCALERS: dict[str, Callable[..., Upscaler]] = {"lanczos": LanczosUpscaler, "esrgan_onnx": EsrganOnnxUpscaler}


def build_upscaler(name: str, scale: int, **options) -> Upscaler:
    """Registry: ``lanczos`` | ``esrgan_onnx`` (options: model_path, tile_size, tile_pad, providers)."""
    try:
        builder = UPSCALERS[name]
    except KeyError:
        raise ValueError(f"unknown upscaler {name!r}; choose from {sorted(UPSCALERS)}") from None
    return builder(scale, **options)


class UpscalerSettings(BaseModel):
    """Which upscaler the superres stage runs (its params section inherits these keys); upper_bound reads the
    same settings from superres's manifest, so its exact views are upscaled exactly like the generated ones."""

    model_config = ConfigDict(extra="forbid")
    backend: Literal["lanczos", "esrgan_onnx"] = Field("lanczos", description="upscaler")
    scale: int = Field(2, ge=1, le=8, description="upsampling factor (1 copies the views through)")
    model_path: str | None = Field(None, description="esrgan_onnx: the .onnx file")
    tile_size: int = Field(256, ge=32, description="esrgan_onnx: tile side for large or fixed-size inputs")


def upscaler_from_settings(settings: UpscalerSettings) -> Upscaler:
    """The configured upscaler; Lanczos at scale 1 is the identity (no resampling). Raises ValueError when
    ``esrgan_onnx`` has no model_path."""
    if settings.backend == "esrgan_onnx":
        if not settings.model_path:
            raise ValueError("superres.backend = 'esrgan_onnx' needs superres.model_path (a Real-ESRGAN .onnx file)")
        return build_upscaler(settings.backend, settings.scale, model_path=settings.model_path,
                              tile_size=settings.tile_size)
    return build_upscaler(settings.backend, settings.scale) if settings.scale > 1 else (lambda images: images)

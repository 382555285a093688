"""Background augmentation: paste random textures behind the object of a white-background view.

Zero-1-to-3 (and its emulator) draws every novel view on white, so an encoder trained on the views alone never
sees a cluttered background, and real test photographs have one. Compositing a texture behind each view's
foreground turns the background cells into real clutter for the contrastive and background losses, without
touching the pose labels. Beyond the paper (it trains on the white views as they are); off with
``train.background_aug = 0``.

- :func:`foreground_masks` recovers each view's foreground from its white background: the near-white pixels
  connected to the image border are background (white parts inside the object stay foreground).
- :func:`procedural_textures` makes the textures: smooth multi-scale colour noise, a colour gradient, random
  line segments and random polygons. It is a different generator from the synthetic world's test clutter
  (``meshpose.synth.scene.clutter_background``: a flat colour, rectangles and ellipses), so a gain on cluttered
  test photos is not the encoder learning the test generator.
- :class:`BackgroundBank` draws a texture per image (random texture, random crop, random flips).
- :class:`BackgroundAugmenter` ties them to a training set: ``augmenter(idx, generator)`` gives the
  ``alpha``/``backgrounds`` arguments of :func:`meshpose.model.augment.augment_views` for a batch.
"""

from __future__ import annotations

import cv2
import numpy as np
import torch

__all__ = ["foreground_masks", "procedural_textures", "BackgroundBank", "BackgroundAugmenter"]


def foreground_masks(images: np.ndarray, tolerance: int = 24, erode_px: int = 1) -> np.ndarray:
    """Foreground masks of views on white.

    Args:
        images: (N, S, S, 3) uint8 RGB, background white (≥ 255 − tolerance in every channel).
        tolerance: grey levels below 255 still counted as background white.
        erode_px: foreground shrunk by this many pixels so the anti-aliased white fringe is not pasted.
    Returns:
        (N, S, S) bool, True on the object.
    """
    images = np.asarray(images)
    if images.ndim != 4 or images.shape[-1] != 3 or images.dtype != np.uint8:
        raise ValueError(f"images must be (N, S, S, 3) uint8, got {images.shape} {images.dtype}")
    out = np.empty(images.shape[:3], bool)
    kernel = np.ones((2 * erode_px + 1, 2 * erode_px + 1), np.uint8) if erode_px > 0 else None
    for i, image in enumerate(images):
        white = (image.min(axis=-1) >= 255 - tolerance).astype(np.uint8)
        _, labels = cv2.connectedComponents(white, connectivity=4)  # non-white pixels get label 0
        edge = np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]])
        background = np.isin(labels, np.unique(edge[edge > 0]))
        fg = (~background).astype(np.uint8)
        if kernel is not None:
            fg = cv2.erode(fg, kernel)
        out[i] = fg.astype(bool)
    return out


def _smooth_noise(size: int, rng: np.random.Generator) -> np.ndarray:
    """(S, S, 3) float32 in [0, 1]: two to four octaves of bicubically upsampled colour noise."""
    field = np.zeros((size, size, 3), np.float32)
    weight = 0.0
    for octave in range(int(rng.integers(2, 5))):
        cells = max(2, int(2 ** (octave + 1 + rng.integers(0, 2))))
        amp = 0.6 ** octave
        coarse = rng.random((cells, cells, 3), dtype=np.float32)
        field += amp * cv2.resize(coarse, (size, size), interpolation=cv2.INTER_CUBIC)
        weight += amp
    return np.clip(field / weight, 0.0, 1.0)


def procedural_textures(count: int, size: int, seed: int = 0) -> np.ndarray:
    """``count`` random background textures (count, S, S, 3) uint8, reproducible from ``seed``."""
    rng = np.random.default_rng(seed)
    out = np.empty((count, size, size, 3), np.uint8)
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32) / max(size - 1, 1)
    for i in range(count):
        c0, c1 = rng.random(3, dtype=np.float32), rng.random(3, dtype=np.float32)
        direction = rng.uniform(0, 2 * np.pi)
        t = (np.cos(direction) * xx + np.sin(direction) * yy)
        t = (t - t.min()) / max(float(np.ptp(t)), 1e-6)
        gradient = c0 * (1 - t[..., None]) + c1 * t[..., None]
        mix = rng.uniform(0.3, 0.9)
        image = (255.0 * (mix * _smooth_noise(size, rng) + (1 - mix) * gradient)).astype(np.uint8)
        for _ in range(int(rng.integers(4, 40))):
            color = tuple(int(c) for c in rng.integers(0, 256, 3))
            if rng.random() < 0.5:
                p0, p1 = (tuple(int(v) for v in rng.integers(-size // 4, size + size // 4, 2)) for _ in range(2))
                cv2.line(image, p0, p1, color, thickness=int(rng.integers(1, max(2, size // 16))),
                         lineType=cv2.LINE_AA)
            else:
                centre = rng.uniform(0, size, 2)
                radius = rng.uniform(size / 16, size / 3)
                corners = int(rng.integers(3, 7))
                angles = np.sort(rng.uniform(0, 2 * np.pi, corners))
                points = centre + radius * np.stack([np.cos(angles), np.sin(angles)], -1) * rng.uniform(
                    0.5, 1.0, (corners, 1))
                cv2.fillPoly(image, [np.round(points).astype(np.int32)], color, lineType=cv2.LINE_AA)
        image = cv2.GaussianBlur(image, (0, 0), sigmaX=float(rng.uniform(0.3, 1.5)))
        noisy = image.astype(np.float32) + rng.normal(0.0, rng.uniform(0.0, 12.0), image.shape)
        out[i] = np.clip(np.round(noisy), 0, 255).astype(np.uint8)
    return out


class BackgroundBank:
    """Random textures to paste behind views.

    Args:
        textures: (M, T, T, 3) uint8 RGB, T ≥ the crop size.
        crop: side S of the crops :meth:`draw` returns (the training image size).
        device: where :meth:`draw` returns its tensors.
    """

    def __init__(self, textures: np.ndarray, crop: int, device: torch.device | str = "cpu"):
        textures = np.asarray(textures)
        if textures.ndim != 4 or textures.shape[-1] != 3 or len(textures) == 0:
            raise ValueError(f"textures must be (M, T, T, 3) with M ≥ 1, got {textures.shape}")
        if min(textures.shape[1:3]) < crop:
            raise ValueError(f"textures of {textures.shape[1]}×{textures.shape[2]} px cannot give {crop} px crops")
        self.textures = torch.from_numpy(np.ascontiguousarray(textures)).permute(0, 3, 1, 2).contiguous()
        self.crop = int(crop)
        self.device = torch.device(device)

    def draw(self, count: int, generator: torch.Generator) -> torch.Tensor:
        """(count, 3, S, S) float32 in [0, 1]: random crops of random textures, each randomly flipped."""
        idx = torch.randint(len(self.textures), (count,), generator=generator)
        flips = torch.rand(count, 2, generator=generator) < 0.5
        y0 = torch.randint(self.textures.shape[2] - self.crop + 1, (count,), generator=generator)
        x0 = torch.randint(self.textures.shape[3] - self.crop + 1, (count,), generator=generator)
        picked = []
        for i in range(count):
            t = self.textures[idx[i], :, y0[i]:y0[i] + self.crop, x0[i]:x0[i] + self.crop]
            dims = [d for d, f in zip((1, 2), flips[i].tolist(), strict=True) if f]
            picked.append(t.flip(dims) if dims else t)
        return torch.stack(picked).to(self.device).float().div_(255.0)


class BackgroundAugmenter:
    """Textured backgrounds for a fixed set of white-background training views.

    Args:
        images: (N, S, S, 3) uint8 RGB views on white, at the training size.
        probability: chance that a view in a batch gets a texture (the rest stay on white).
        num_textures: textures generated (:func:`procedural_textures`, 1.5·S px, cropped to S).
        seed: seed of the textures.
        device: device of the returned tensors.
    """

    def __init__(self, images: np.ndarray, probability: float, num_textures: int = 256, seed: int = 0,
                 device: torch.device | str = "cpu"):
        if not 0.0 < probability <= 1.0:
            raise ValueError(f"probability must be in (0, 1], got {probability}")
        images = np.asarray(images)
        self.probability = float(probability)
        self.device = torch.device(device)
        self.masks = torch.from_numpy(foreground_masks(images))  # (N, S, S) bool, CPU
        size = images.shape[1]
        self.bank = BackgroundBank(procedural_textures(num_textures, size * 3 // 2, seed), size, device=self.device)

    def __call__(self, idx: torch.Tensor, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        """(alpha (B, S, S) float32, backgrounds (B, 3, S, S) float32) of the views ``idx`` (B,) int64: a texture
        with ``probability``, otherwise white (1.0), which leaves the view unchanged."""
        b = len(idx)
        backgrounds = self.bank.draw(b, generator)
        keep_white = (torch.rand(b, generator=generator) >= self.probability).to(self.device)
        backgrounds[keep_white] = 1.0
        return self.masks[idx].to(self.device).float(), backgrounds

"""The supervised baseline: a pose classifier on the encoder's backbone, trained on posed images (like the
paper's Res50-Generic with the same annotations as the few-shot protocol).

The backbone is the encoder Φ's (same architecture, same seed, trained from scratch like Φ); its deepest features
are global-average-pooled into three linear heads classifying azimuth (``azimuth_bins`` over [0°, 360°)),
elevation and θ bins; cross-entropy; the trainer's seed, optimiser, LR schedule, batch size and in-plane
augmentation (the θ label follows the augmentation exactly: R' = Rz(φ)·R). A prediction is the bin centre refined
by the probability-weighted mean of the neighbouring bins.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from pydantic import BaseModel, ConfigDict, Field
from torch import nn

from meshpose.geometry.pose import pascal_pose_to_rotmat, rotmat_to_pascal_pose
from meshpose.model.encoder import tone_mapped

__all__ = ["ClassifierSettings", "AngleBins", "angle_bins", "angle_labels", "PoseClassifier", "train_supervised",
           "ClassifierHypothesis", "predict_supervised", "save_classifier", "load_classifier"]


class ClassifierSettings(BaseModel):
    """The classes of the pose classifier."""

    model_config = ConfigDict(extra="forbid")
    azimuth_bins: int = Field(24, ge=2, description="azimuth classes over [0°, 360°)")
    elevation_bins: int = Field(18, ge=1, description="elevation classes over elevation_range_deg")
    elevation_range_deg: tuple[float, float] = Field((-90.0, 90.0), description="elevation class range")
    theta_bins: int = Field(18, ge=1, description="in-plane rotation classes over theta_range_deg")
    theta_range_deg: tuple[float, float] = Field((-45.0, 45.0), description="θ class range")


@dataclass(frozen=True)
class AngleBins:
    """Uniform classes of one angle (degrees). Circular bins cover [low, low + 360) with centres at low + i·w."""

    count: int
    low: float
    high: float
    circular: bool = False

    @property
    def width(self) -> float:
        return (self.high - self.low) / self.count

    def centres(self) -> np.ndarray:
        offset = 0.0 if self.circular else 0.5
        return self.low + (np.arange(self.count) + offset) * self.width

    def index(self, degrees: np.ndarray) -> np.ndarray:
        """Class of each angle (int64); circular: nearest centre modulo 360; linear: clipped into the range."""
        x = np.asarray(degrees, np.float64)
        if self.circular:
            return (np.round((x - self.low) / self.width).astype(np.int64)) % self.count
        return np.clip(np.floor((x - self.low) / self.width), 0, self.count - 1).astype(np.int64)

    def decode(self, probs: np.ndarray, top: int = 1) -> np.ndarray:
        """(N, C) class probabilities → (N, top) angles: the ``top`` best classes, each refined by the
        probability-weighted mean over itself and its two neighbours (circular mean for azimuth)."""
        probs = np.asarray(probs, np.float64)
        order = np.argsort(-probs, axis=1)[:, :top]
        centres = self.centres()
        out = np.zeros(order.shape)
        for n in range(probs.shape[0]):
            for j, c in enumerate(order[n]):
                nb = np.array([c - 1, c, c + 1])
                if self.circular:
                    nb %= self.count
                    w = probs[n, nb]
                    ang = np.radians(centres[nb])
                    out[n, j] = math.degrees(math.atan2((w * np.sin(ang)).sum(), (w * np.cos(ang)).sum())) % 360.0
                else:
                    nb = nb[(nb >= 0) & (nb < self.count)]
                    w = probs[n, nb]
                    out[n, j] = float((w * centres[nb]).sum() / max(w.sum(), 1e-12))
        return out


def angle_bins(settings: ClassifierSettings) -> dict[str, AngleBins]:
    return {"azimuth": AngleBins(settings.azimuth_bins, 0.0, 360.0, circular=True),
            "elevation": AngleBins(settings.elevation_bins, *settings.elevation_range_deg),
            "theta": AngleBins(settings.theta_bins, *settings.theta_range_deg)}


class PoseClassifier(nn.Module):
    """The encoder's backbone, global average pooling of its deepest stage, one linear head per angle.

    Input (B, 3, S, S) float in [0, 1], toned like the encoder's (``encoder.tone``); output {name: (B, classes)
    logits} for azimuth, elevation, theta."""

    def __init__(self, encoder: nn.Module, classes: dict[str, int]):
        super().__init__()
        self.backbone, self.tone = encoder.backbone, encoder.tone
        self.register_buffer("pixel_mean", encoder.pixel_mean.clone(), persistent=False)
        self.register_buffer("pixel_std", encoder.pixel_std.clone(), persistent=False)
        width = self.backbone.stage_channels[-1]
        self.heads = nn.ModuleDict({name: nn.Linear(width, n) for name, n in classes.items()})

    def forward(self, images: torch.Tensor) -> dict[str, torch.Tensor]:
        x = (tone_mapped(images, self.tone) - self.pixel_mean) / self.pixel_std
        pooled = self.backbone.forward_features(x)[-1].mean(dim=(2, 3))
        return {name: head(pooled) for name, head in self.heads.items()}


def angle_labels(R: np.ndarray, bins: dict[str, AngleBins]) -> dict[str, np.ndarray]:
    a, e, t = rotmat_to_pascal_pose(np.asarray(R, np.float64))
    angles = {"azimuth": np.degrees(a) % 360.0, "elevation": np.degrees(e), "theta": np.degrees(t)}
    return {name: bins[name].index(angles[name]) for name in bins}


def train_supervised(images: np.ndarray, rotations: np.ndarray, config, settings: ClassifierSettings,
                     epochs: int, progress_description: str = "supervised baseline") -> tuple[PoseClassifier, list]:
    """Train the pose classifier on posed images (the trainer's seed, optimiser, LR schedule, batch size and
    augmentation, ``meshpose.model.view_augmenter``: in-plane rotation, zoom, backgrounds, darker paint, colour
    jitter; a zoom leaves the pose label as it is). images (N, S, S, 3) uint8; rotations (N, 3, 3) object frame →
    camera. Returns (classifier in eval mode, history of {epoch, loss, seconds, images_per_s})."""
    from meshpose.model.augment import resize_images
    from meshpose.model.encoder import build_encoder
    from meshpose.model.trainer import lr_schedule_lambda, resolve_device
    from meshpose.model.view_augmenter import ViewAugmenter
    from meshpose.progress import progress_bar

    bins = angle_bins(settings)
    images = resize_images(np.asarray(images), config.image_size)
    device = resolve_device(config.device)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(config.seed)
        gen = torch.Generator().manual_seed(config.seed)
        encoder = build_encoder(config.encoder, d=config.d, stride=config.resolved_stride(),
                                weights=config.encoder_weights, tone=config.input_tone)
        model = PoseClassifier(encoder, {n: b.count for n, b in bins.items()}).to(device)
        optimizer = torch.optim.Adam(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
        n = len(images)
        steps = -(-n // config.batch_size)
        scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lr_schedule_lambda(config, epochs * steps))
        rotations_t = torch.from_numpy(np.asarray(rotations, np.float32))
        augmenter = ViewAugmenter(images, config, device)
        history = []
        model.train()
        with progress_bar(progress_description, total=max(1, epochs * steps)) as advance:
            for epoch in range(epochs):
                t0, total, seen = time.perf_counter(), 0.0, 0
                perm = torch.randperm(n, generator=gen)
                for idx in perm.split(config.batch_size):
                    if len(idx) < 2:  # BatchNorm
                        continue
                    batch = augmenter(idx, rotations_t[idx], gen)  # the trainer's augmentation, zooms and all
                    x, R = batch.images, batch.rotations
                    labels = angle_labels(R.detach().cpu().numpy(), bins)
                    logits = model(x)
                    loss = sum(F.cross_entropy(logits[name], torch.as_tensor(labels[name], device=device))
                               for name in bins)
                    optimizer.zero_grad(set_to_none=True)
                    loss.backward()
                    optimizer.step()
                    scheduler.step()
                    total += float(loss.detach()) * len(idx)
                    seen += len(idx)
                    advance()
                seconds = time.perf_counter() - t0
                history.append({"epoch": epoch, "loss": total / max(seen, 1), "seconds": seconds,
                                "images_per_s": seen / seconds if seconds > 0 else float("nan")})
        model.eval()
    return model, history


@dataclass
class ClassifierHypothesis:
    rotation: np.ndarray


@torch.no_grad()
def predict_supervised(model: PoseClassifier, crops: np.ndarray, settings: ClassifierSettings, image_size: int,
                       top: int = 3, batch_size: int = 32) -> list[list[ClassifierHypothesis]]:
    """Top-``top`` pose hypotheses per crop: the best azimuth classes, each with the best elevation and θ."""
    from meshpose.model.augment import images_to_tensor, resize_images

    bins = angle_bins(settings)
    device = next(model.parameters()).device
    crops = resize_images(np.asarray(crops), image_size)
    probs: dict[str, list[np.ndarray]] = {name: [] for name in bins}
    for i in range(0, len(crops), batch_size):
        logits = model(images_to_tensor(crops[i:i + batch_size], device))
        for name in bins:
            probs[name].append(torch.softmax(logits[name], dim=1).cpu().numpy())
    p = {name: np.concatenate(v) for name, v in probs.items()}
    az = bins["azimuth"].decode(p["azimuth"], top=top)
    el = bins["elevation"].decode(p["elevation"], top=1)[:, 0]
    th = bins["theta"].decode(p["theta"], top=1)[:, 0]
    out = []
    for n in range(len(crops)):
        R = pascal_pose_to_rotmat(np.radians(az[n]), np.radians(np.full(top, el[n])), np.radians(np.full(top, th[n])))
        out.append([ClassifierHypothesis(np.asarray(Rj, np.float64)) for Rj in np.reshape(R, (-1, 3, 3))])
    return out


def save_classifier(path, model: PoseClassifier, settings: ClassifierSettings, encoder: str, d: int, stride: int,
                    image_size: int) -> None:
    """Write the classifier (state dict + what rebuilds it) to ``path`` atomically; weights-only loadable."""
    import json

    from meshpose.checkpoints import write_checkpoint

    meta = {"classes": settings.model_dump(mode="json"), "encoder": encoder, "d": int(d), "stride": int(stride),
            "image_size": int(image_size), "input_tone": model.tone}
    write_checkpoint(path, model, json.dumps(meta, sort_keys=True))


def load_classifier(path, device="cpu") -> tuple[PoseClassifier, ClassifierSettings, int]:
    """→ (classifier in eval mode, its classes, its input image size); ArtifactError names a bad file."""
    import json

    from meshpose.checkpoints import read_checkpoint
    from meshpose.model.encoder import build_encoder
    from schemas.parquet import ArtifactError

    state, settings_json = read_checkpoint(path, "classifier")
    try:
        meta = json.loads(settings_json)
        settings = ClassifierSettings.model_validate(meta["classes"])
        bins = angle_bins(settings)
        model = PoseClassifier(build_encoder(meta["encoder"], d=meta["d"], stride=meta["stride"],
                                             tone=meta.get("input_tone", "linear")),
                               {n: b.count for n, b in bins.items()})
        model.load_state_dict(state, strict=True)
    except Exception as exc:
        raise ArtifactError(f"{path}: not a valid classifier checkpoint ({exc})") from exc
    return model.to(device).eval(), settings, int(meta["image_size"])

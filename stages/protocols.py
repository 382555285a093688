"""Protocols with annotated training images: few-shot (the paper's Table 1, k ∈ {7, 20, 50}) and the supervised
baseline with the same k annotations (a pose classifier on the same encoder, like the paper's Res50-Generic).

Library code for the stages layer: ``pipeline bench`` (and evaluate, when it learns these protocols) call
:func:`run_few_shot` and :func:`run_supervised` on a workspace whose chain has run up to superres (the zero-
annotation chain's train stage, when present, lends its silhouette calibration of the unannotated view sets).

Few-shot (paper §4.1: "we exploited the annotated images to train the anchor neural mesh while jointly
optimizing other neural meshes with unannotated images"). The first k training images (image order; the sets
are nested, the 7 are among the 20) are annotated: their rows of ``prepare/hidden/gt_poses.parquet`` — only
those k rows — give each input camera's pose (a₀, e₀, θ₀) in the object frame. Their view sets get the views'
rotations on Zero-1-to-3's nominal orbit composed with that pose, in the object frame:

    R_m = pascal_pose_to_rotmat(a₀ + Δaz_m, e₀ + Δel_m, θ₀)          (:func:`annotated_view_rotations`)

— the emulator's true orbit without knowledge of its noise (σ, Janus flips stay unknown, as with the real
model). All k view sets train one mesh, the anchor, whose frame is therefore the object frame (no R_align at
test time). The other training images' view sets (calibrated upright instance frames, as in stage train) train
their own instance meshes jointly with the same encoder; they are then merged into the anchor (anchor = 0,
stage merge's strategy and thresholds) and the category mesh is fine-tuned on the anchor's and the merged
instances' views (stage merge's ``finetune_epochs``). With k ≥ the number of training images there is nothing
unannotated and the anchor alone is the category mesh. The annotated views are zoomed by 1/s like calibrated
ones, with the scale s measured from their silhouettes at the known poses (:func:`known_pose_scale`).

Supervised baseline: the same backbone as the encoder Φ (same architecture, same seed, trained from scratch
like Φ), global-average-pooled deepest features → three linear heads classifying azimuth (24 bins of 15°),
elevation and θ bins; cross-entropy; trained with the same optimiser settings and epochs as stage train on the
*same data the few-shot anchor gets*: the k annotated view sets with their object-frame orbit rotations
(``data='views'``; ``data='inputs'`` keeps only each set's Δ = (0, 0) view, i.e. the k annotated images as the
generator saw them). In-plane rotation augmentation adds φ to the θ label exactly (R' = Rz(φ)·R). The
prediction is the bin centre refined by the probability-weighted mean of the neighbouring bins. Both protocols
are scored on evaluate's test crops without any alignment (``score_without_alignment``).
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
import torch.nn.functional as F
from pydantic import BaseModel, ConfigDict, Field
from torch import nn

from meshpose.geometry.pose import pascal_pose_to_rotmat, rotmat_to_pascal_pose
from meshpose.model.camera import VirtualCamera
from meshpose.model.trainer import make_camera
from schemas.evaluate import PredictionRow, ProtocolMetrics
from schemas.generate import VIEWS_NPZ, ViewRow
from schemas.io import atomic_write_text
from schemas.npz import read_npz
from schemas.parquet import read_rows, write_rows
from schemas.prepare import GtPoseRow
from stages.base import BaseConfig, ConfigError, Workspace

__all__ = ["FewShotSettings", "SupervisedSettings", "ProtocolOutcome", "TestBench", "annotated_ids",
           "read_annotations", "annotated_view_rotations", "known_pose_scale", "annotated_views",
           "train_few_shot", "run_few_shot", "PoseClassifier", "AngleBins", "train_supervised", "run_supervised",
           "PROTOCOLS_DIR", "MAX_ABS_ELEVATION_DEG"]

PROTOCOLS_DIR = "protocols"  # artifacts/protocols/<protocol>/ inside the workspace
MAX_ABS_ELEVATION_DEG = 89.0  # Zero-1-to-3's polar angle cannot pass the pole (the emulator clips the same)


class FewShotSettings(BaseModel):
    """How the few-shot protocol is run."""

    model_config = ConfigDict(extra="forbid")
    k: int = Field(ge=1, description="annotated training images (the first k, image order)")
    unannotated: bool = Field(True, description="train the other training images' instance meshes jointly and "
                                                "merge them into the anchor (the paper); false = anchor only")
    rescale: bool = Field(True, description="zoom the annotated views by 1/s, s from their silhouettes at the "
                                            "known poses (as stage train does with its calibration)")
    epochs: int | None = Field(None, ge=1, description="training epochs; None = train.epochs (the merge "
                                                       "fine-tune keeps merge.finetune_epochs)")


class SupervisedSettings(BaseModel):
    """The pose classifier baseline."""

    model_config = ConfigDict(extra="forbid")
    k: int = Field(ge=1, description="annotated training images (the same first k as few-shot)")
    data: Literal["views", "inputs"] = Field(
        "views", description="'views': the k annotated view sets with their orbit poses (what the few-shot anchor "
                             "gets); 'inputs': only each set's Δ = (0, 0) view (the k annotated images)")
    azimuth_bins: int = Field(24, ge=2, description="azimuth classes over [0°, 360°)")
    elevation_bins: int = Field(18, ge=1, description="elevation classes over elevation_range_deg")
    elevation_range_deg: tuple[float, float] = Field((-90.0, 90.0), description="elevation class range")
    theta_bins: int = Field(18, ge=1, description="in-plane rotation classes over theta_range_deg")
    theta_range_deg: tuple[float, float] = Field((-45.0, 45.0), description="θ class range")
    epochs: int | None = Field(None, ge=1, description="None = train.epochs; with data='inputs' the epochs are "
                                                       "multiplied so that the number of steps matches 'views'")
    rescale: bool = Field(True, description="zoom the views by 1/s like the few-shot anchor's")


@dataclass
class ProtocolOutcome:
    """What a protocol run gives back: its metrics, prediction rows, per-image errors (°) and timings (s)."""

    metrics: ProtocolMetrics
    rows: list[PredictionRow]
    errors_deg: np.ndarray
    seconds: dict[str, float] = field(default_factory=dict)
    info: dict[str, Any] = field(default_factory=dict)


# ------------------------------------------------------------------------------------------- annotations
def annotated_ids(object_ids: list[str], k: int) -> list[str]:
    """The k annotated training images: the first k in image order (so the sets are nested across k).

    Raises ConfigError when there are fewer than k view sets (set prepare.num_train ≥ k)."""
    ordered = sorted(object_ids)
    if len(ordered) < k:
        raise ConfigError(f"few-shot k = {k}: only {len(ordered)} training view sets; set prepare.num_train ≥ {k}")
    return ordered[:k]


def read_annotations(ws: Workspace, image_ids: list[str]) -> dict[str, GtPoseRow]:
    """The ground-truth pose rows of exactly ``image_ids`` (the annotated images); nothing else is kept."""
    wanted = set(image_ids)
    rows = {r.image_id: r for r in read_rows(ws.hidden_dir("prepare") / "gt_poses.parquet", GtPoseRow)
            if r.image_id in wanted}
    missing = sorted(wanted - set(rows))
    if missing:
        raise ConfigError(f"no ground-truth pose for annotated image(s) {missing[:5]} (synthetic source only)")
    return rows


def annotated_view_rotations(gt: GtPoseRow, views: list[ViewRow]) -> np.ndarray:
    """Object frame → camera rotations of an annotated image's views on the nominal Zero-1-to-3 orbit.

    Args:
        gt: the input image's pose (degrees): (a₀, e₀, θ₀).
        views: its view rows (Δaz, Δel in degrees), in the order wanted.
    Returns:
        (M, 3, 3) float64, ``pascal_pose_to_rotmat(a₀ + Δaz, clip(e₀ + Δel, ±89°), θ₀)``.
    """
    d = np.array([[v.delta_azimuth_deg, v.delta_elevation_deg] for v in views], np.float64).reshape(-1, 2)
    azimuth = np.radians(gt.azimuth_deg + d[:, 0])
    elevation = np.radians(np.clip(gt.elevation_deg + d[:, 1], -MAX_ABS_ELEVATION_DEG, MAX_ABS_ELEVATION_DEG))
    theta = np.full(len(d), np.radians(gt.theta_deg))
    return pascal_pose_to_rotmat(azimuth, elevation, theta).reshape(-1, 3, 3)


def known_pose_scale(views: np.ndarray, rotations: np.ndarray, camera: VirtualCamera, grid: int = 28,
                     keep_fraction: float = 0.9, object_extent: float = 1.0, white_threshold: int = 245) -> float:
    """Apparent size of a view set relative to the virtual camera, from its silhouettes at known poses.

    The robust visual hull (voxels inside ≥ ``keep_fraction`` of the silhouettes) is carved with the virtual
    camera at the given object-frame rotations; its longest bounding-box side (object units, object frame) over
    the category's unit extent is the scale s (views are s times larger than the camera predicts) — the same
    convention as meshpose.model.orbit_calibration, without its search over (e₀, θ₀). Two passes: a ±0.9 box,
    then a box fitted to the first hull. Fewer than 3 views cannot bound the depth: returns 1.

    Args:
        views: (M, S, S, 3) uint8 on white. rotations: (M, 3, 3) object frame → camera. camera: the virtual one.
    """
    if len(views) < 3:
        return 1.0
    S = camera.image_size
    masks = torch.as_tensor((np.asarray(views) < white_threshold).any(-1))
    if masks.shape[-1] != S:
        masks = F.interpolate(masks[:, None].float(), size=(S, S), mode="nearest")[:, 0] > 0.5
    R = torch.as_tensor(np.asarray(rotations, np.float64))

    def extent(box: float) -> float:
        axis = torch.linspace(-box, box, grid, dtype=torch.float64)
        voxels = torch.stack(torch.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)
        cam = torch.einsum("mij,nj->mni", R, voxels)
        depth = camera.distance - cam[..., 2]
        u = camera.focal_px * cam[..., 0] / depth + S / 2
        v = -camera.focal_px * cam[..., 1] / depth + S / 2
        cols, rows = torch.floor(u).long(), torch.floor(v).long()
        ok = (cols >= 0) & (cols < S) & (rows >= 0) & (rows < S)
        idx = torch.arange(len(R))[:, None].expand_as(cols)
        inside = torch.zeros_like(ok)
        inside[ok] = masks[idx[ok], rows[ok], cols[ok]]
        kept = inside.float().mean(0) >= keep_fraction
        if not kept.any():
            return object_extent
        pts = voxels[kept]
        return float((pts.max(0).values - pts.min(0).values).max()) + float(axis[1] - axis[0])

    scale = extent(0.9) / object_extent
    return extent(min(0.9, 0.65 * max(scale, 0.3))) / object_extent


def annotated_views(ws: Workspace, image_ids: list[str], by_object: dict[str, list[ViewRow]],
                    annotations: dict[str, GtPoseRow], camera: VirtualCamera | None, inputs_only: bool = False):
    """Images and object-frame rotations of the annotated view sets.

    ``camera`` given: each set is zoomed by 1/s (:func:`known_pose_scale`). ``inputs_only``: only the
    Δ = (0, 0) view of each set. Returns images (N, S, S, 3) uint8, rotations (N, 3, 3) float32, scales {id: s}.
    """
    from meshpose.model.orbit_calibration import rescale_views

    images, rotations, scales = [], [], {}
    for oid in image_ids:
        rows = by_object[oid]
        views = read_npz(ws.resolve(rows[0].path), VIEWS_NPZ)["images"][[r.view_index for r in rows]]
        R = annotated_view_rotations(annotations[oid], rows)
        s = known_pose_scale(views, R, camera) if camera is not None else 1.0
        scales[oid] = s
        views = rescale_views(views, s)
        if inputs_only:
            keep = [i for i, r in enumerate(rows) if r.delta_azimuth_deg == 0 and r.delta_elevation_deg == 0][:1]
            views, R = views[keep], R[keep]
        images.append(views)
        rotations.append(R)
    return np.concatenate(images), np.concatenate(rotations).astype(np.float32), scales


# ------------------------------------------------------------------------------------------------ test set
class TestBench:
    """Evaluate's test set of a workspace, cropped once per virtual camera, and its pose estimators (the fast
    mode's pose grid depends only on the camera and the mesh vertices, so it is built once and shared)."""

    def __init__(self, ws: Workspace, params: dict[str, Any]):
        from stages.evaluate import Config as EvaluateSection
        from stages.evaluate import load_test_set

        self.ws, self.params = ws, params
        self.base = BaseConfig.from_params(params)
        self.cfg = EvaluateSection.from_params(params)
        self.tests = load_test_set(ws, self.cfg.max_images)
        if not self.tests["ids"]:
            raise RuntimeError(f"{ws.root}: no test images")
        self._crops: dict[tuple, np.ndarray] = {}
        self._estimators: dict[tuple, Any] = {}

    @staticmethod
    def _camera_key(camera: VirtualCamera) -> tuple:
        return (camera.image_size, round(camera.focal_px, 6), round(camera.distance, 6), camera.feature_stride)

    def crops(self, camera: VirtualCamera) -> np.ndarray:
        from stages.evaluate import crop_test_images

        key = self._camera_key(camera)
        if key not in self._crops:
            self._crops[key] = crop_test_images(self.tests, camera)
        return self._crops[key]

    def estimator(self, camera: VirtualCamera, vertices: np.ndarray, faces: np.ndarray):
        from stages.evaluate import PoseEstimatorRun

        key = (self._camera_key(camera), np.asarray(vertices, np.float32).tobytes())
        if key not in self._estimators:
            self._estimators[key] = PoseEstimatorRun(self.cfg, camera, vertices, faces)
        return self._estimators[key]

    def score(self, hyps: list[list], protocol: str) -> tuple[ProtocolMetrics, list[PredictionRow], np.ndarray]:
        from stages.evaluate import score_without_alignment

        return score_without_alignment(self.tests, hyps, protocol, self.base.category)


# ----------------------------------------------------------------------------------------------- few-shot
@dataclass
class FewShotModel:
    """The few-shot category model: encoder, mesh (object frame) and the camera its views were read with."""

    encoder: nn.Module
    features: np.ndarray  # (K, d) float32 unit rows, object frame
    vertices: np.ndarray  # (K, 3) float32
    faces: np.ndarray  # (F, 3) int64
    camera: VirtualCamera
    info: dict[str, Any]


def _sections(params: dict[str, Any]):
    from stages.merge import Config as MergeSection
    from stages.train import Config as TrainSection

    return BaseConfig.from_params(params), TrainSection.from_params(params), MergeSection.from_params(params)


def train_few_shot(ws: Workspace, params: dict[str, Any], settings: FewShotSettings) -> FewShotModel:
    """Train the few-shot category model of a workspace (module docstring). Reads the views, k GT rows."""
    from meshpose.model.merge import merge_meshes
    from meshpose.model.neural_mesh import NeuralMeshBank
    from stages.train import (
        calibrate_view_sets,
        load_calibration,
        load_view_sets,
        set_threads,
        stack_views,
        train_with_progress,
        trainer_config,
    )

    base, train_cfg, merge_cfg = _sections(params)
    set_threads(base)
    object_ids, by_object = load_view_sets(ws)
    annotated = annotated_ids(object_ids, settings.k)
    annotations = read_annotations(ws, annotated)
    config = trainer_config(train_cfg, base, **({"epochs": settings.epochs} if settings.epochs else {}))
    camera = make_camera(config)
    a_images, a_rot, scales = annotated_views(ws, annotated, by_object, annotations,
                                              camera if settings.rescale else None)
    chosen = set(annotated)
    unannotated = [oid for oid in object_ids if oid not in chosen] if settings.unannotated else []
    calibration = None
    if unannotated and train_cfg.orbit_calibration:
        calibration = load_calibration(ws) or {}
        missing = [oid for oid in unannotated if oid not in calibration]
        if missing:
            calibration |= calibrate_view_sets(ws, missing, by_object, config)
    images, mesh_ids, rotations = a_images, np.zeros(len(a_images), np.int64), a_rot
    if unannotated:
        u_images, u_ids, u_rot = stack_views(ws, unannotated, by_object, calibration)
        images = np.concatenate([a_images, u_images])
        mesh_ids = np.concatenate([mesh_ids, u_ids + 1])
        rotations = np.concatenate([a_rot, u_rot])
    t0 = time.time()
    result = train_with_progress(images, mesh_ids, rotations, config, f"few-shot {settings.k}: train",
                                 num_meshes=1 + len(unannotated))
    info: dict[str, Any] = {"annotated": len(annotated), "unannotated": len(unannotated),
                            "views": int(len(images)), "epochs": config.epochs,
                            "train_s": round(time.time() - t0, 2),
                            "scales": {k: round(v, 3) for k, v in scales.items()}}
    encoder = result.encoder
    features = result.features.detach().cpu().float()
    if unannotated:
        t0 = time.time()
        merged = merge_meshes(result.vertices, features, strategy=merge_cfg.strategy, anchor=0,
                              tau_merge=merge_cfg.tau_merge, top_k=merge_cfg.top_k, n_coarse=merge_cfg.num_rotations)
        R_anchor_from = np.asarray(merged.R_anchor_from_i, np.float64)
        category = merged.category_features.detach().cpu().float()
        merged_ids = [oid for i, oid in enumerate(unannotated) if merged.merged[i + 1]]
        info |= {"merged": len(merged_ids), "anchor_rotation_deg": float(np.degrees(np.arccos(np.clip(
            (np.trace(R_anchor_from[0]) - 1) / 2, -1, 1))))}
        if merge_cfg.finetune_epochs > 0:
            index = {oid: i + 1 for i, oid in enumerate(unannotated)}
            m_images, _, m_rot = stack_views(ws, merged_ids, by_object, calibration,
                                             frame_change=lambda i: R_anchor_from[index[merged_ids[i]]]) \
                if merged_ids else (a_images[:0], None, a_rot[:0])
            # the anchor's own views are already in the category (= object) frame
            ft_images = np.concatenate([a_images, m_images])
            ft_rot = np.concatenate([a_rot, np.asarray(m_rot, np.float32)])
            bank = NeuralMeshBank(1, result.vertices, result.faces, d=category.shape[-1], features=category[None])
            ft = train_with_progress(ft_images, np.zeros(len(ft_images), np.int64), ft_rot,
                                     trainer_config(train_cfg, base, epochs=merge_cfg.finetune_epochs),
                                     f"few-shot {settings.k}: fine-tune", encoder=encoder.train(), bank=bank)
            encoder, category = ft.encoder, ft.features[0].detach().cpu().float()
        info["merge_s"] = round(time.time() - t0, 2)
        features = category
    else:
        features = features[0]
    return FewShotModel(encoder=encoder.eval(), features=features.numpy().astype(np.float32),
                        vertices=np.asarray(result.vertices, np.float32), faces=np.asarray(result.faces, np.int64),
                        camera=result.camera, info=info)


def run_few_shot(ws: Workspace, params: dict[str, Any], settings: FewShotSettings,
                 bench: TestBench | None = None, write: bool = True) -> ProtocolOutcome:
    """Train the few-shot model and score it on the test set (protocol ``few_shot_<k>``)."""
    protocol = f"few_shot_{settings.k}"
    t0 = time.time()
    model = train_few_shot(ws, params, settings)
    trained = time.time() - t0
    bench = bench or TestBench(ws, params)
    t1 = time.time()
    crops = bench.crops(model.camera)
    hyps = bench.estimator(model.camera, model.vertices, model.faces).estimate_all(model.encoder, model.features,
                                                                                   crops)
    metrics, rows, errors = bench.score(hyps, protocol)
    outcome = ProtocolOutcome(metrics, rows, errors, {"train_s": round(trained, 2),
                                                      "evaluate_s": round(time.time() - t1, 2)}, model.info)
    if write:
        write_outcome(ws, protocol, outcome, settings.model_dump())
    return outcome


# --------------------------------------------------------------------------------------------- supervised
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


def _bins(settings: SupervisedSettings) -> dict[str, AngleBins]:
    return {"azimuth": AngleBins(settings.azimuth_bins, 0.0, 360.0, circular=True),
            "elevation": AngleBins(settings.elevation_bins, *settings.elevation_range_deg),
            "theta": AngleBins(settings.theta_bins, *settings.theta_range_deg)}


class PoseClassifier(nn.Module):
    """The encoder's backbone, global average pooling of its deepest stage, one linear head per angle.

    Input (B, 3, S, S) float in [0, 1]; output {name: (B, classes) logits} for azimuth, elevation, theta."""

    def __init__(self, encoder: nn.Module, classes: dict[str, int]):
        super().__init__()
        self.backbone = encoder.backbone
        self.register_buffer("pixel_mean", encoder.pixel_mean.clone(), persistent=False)
        self.register_buffer("pixel_std", encoder.pixel_std.clone(), persistent=False)
        width = self.backbone.stage_channels[-1]
        self.heads = nn.ModuleDict({name: nn.Linear(width, n) for name, n in classes.items()})

    def forward(self, images: torch.Tensor) -> dict[str, torch.Tensor]:
        x = (images - self.pixel_mean) / self.pixel_std
        pooled = self.backbone.forward_features(x)[-1].mean(dim=(2, 3))
        return {name: head(pooled) for name, head in self.heads.items()}


def _labels(R: np.ndarray, bins: dict[str, AngleBins]) -> dict[str, np.ndarray]:
    a, e, t = rotmat_to_pascal_pose(np.asarray(R, np.float64))
    angles = {"azimuth": np.degrees(a) % 360.0, "elevation": np.degrees(e), "theta": np.degrees(t)}
    return {name: bins[name].index(angles[name]) for name in bins}


def train_supervised(images: np.ndarray, rotations: np.ndarray, config, settings: SupervisedSettings,
                     epochs: int, progress_description: str = "supervised baseline") -> tuple[PoseClassifier, list]:
    """Train the pose classifier on posed images (the trainer's seed, optimiser, LR schedule, batch size and
    in-plane augmentation). images (N, S, S, 3) uint8; rotations (N, 3, 3) object frame → camera.
    Returns (classifier in eval mode, history of {epoch, loss, seconds, images_per_s})."""
    from meshpose.model.augment import augment_views, images_to_tensor, random_inplane_angles, resize_images
    from meshpose.model.backgrounds import BackgroundAugmenter
    from meshpose.model.encoder import build_encoder
    from meshpose.model.trainer import lr_schedule_lambda, resolve_device
    from meshpose.progress import progress_bar

    bins = _bins(settings)
    images = resize_images(np.asarray(images), config.image_size)
    device = resolve_device(config.device)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(config.seed)
        gen = torch.Generator().manual_seed(config.seed)
        encoder = build_encoder(config.encoder, d=config.d, stride=config.resolved_stride(),
                                weights=config.encoder_weights)
        model = PoseClassifier(encoder, {n: b.count for n, b in bins.items()}).to(device)
        optimizer = torch.optim.Adam(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
        n = len(images)
        steps = -(-n // config.batch_size)
        scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lr_schedule_lambda(config, epochs * steps))
        images_t = torch.from_numpy(np.ascontiguousarray(images))
        rotations_t = torch.from_numpy(np.asarray(rotations, np.float32))
        backgrounds = (BackgroundAugmenter(images, config.background_aug, config.background_textures,
                                           seed=config.seed + 1, device=device)
                       if config.background_aug > 0 and n else None)
        history = []
        model.train()
        with progress_bar(progress_description, total=max(1, epochs * steps)) as advance:
            for epoch in range(epochs):
                t0, total, seen = time.perf_counter(), 0.0, 0
                perm = torch.randperm(n, generator=gen)
                for idx in perm.split(config.batch_size):
                    if len(idx) < 2:  # BatchNorm
                        continue
                    angles = random_inplane_angles(len(idx), config.inplane_aug_deg, gen)
                    alpha, texture = backgrounds(idx, gen) if backgrounds is not None else (None, None)
                    x, R = augment_views(images_to_tensor(images_t[idx], device), rotations_t[idx].to(device),
                                         angles.to(device), config.color_jitter, gen, alpha=alpha,
                                         backgrounds=texture)
                    labels = _labels(R.detach().cpu().numpy(), bins)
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
class _Hypothesis:
    rotation: np.ndarray


@torch.no_grad()
def predict_supervised(model: PoseClassifier, crops: np.ndarray, settings: SupervisedSettings, image_size: int,
                       top: int = 3, batch_size: int = 32) -> list[list[_Hypothesis]]:
    """Top-``top`` pose hypotheses per crop: the best azimuth classes, each with the best elevation and θ."""
    from meshpose.model.augment import images_to_tensor, resize_images

    bins = _bins(settings)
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
        out.append([_Hypothesis(np.asarray(Rj, np.float64)) for Rj in np.reshape(R, (-1, 3, 3))])
    return out


def run_supervised(ws: Workspace, params: dict[str, Any], settings: SupervisedSettings,
                   bench: TestBench | None = None, write: bool = True) -> ProtocolOutcome:
    """Train the classifier on the k annotations and score it on the test set (protocol ``supervised_<k>``)."""
    from stages.train import load_view_sets, set_threads, trainer_config

    protocol = f"supervised_{settings.k}"
    base, train_cfg, _ = _sections(params)
    set_threads(base)
    t0 = time.time()
    object_ids, by_object = load_view_sets(ws)
    annotated = annotated_ids(object_ids, settings.k)
    annotations = read_annotations(ws, annotated)
    config = trainer_config(train_cfg, base)
    camera = make_camera(config)
    images, rotations, _ = annotated_views(ws, annotated, by_object, annotations,
                                           camera if settings.rescale else None,
                                           inputs_only=settings.data == "inputs")
    epochs = settings.epochs or train_cfg.epochs
    if settings.data == "inputs" and settings.epochs is None:  # as many steps as with the whole view sets
        per_set = max(1, round(np.mean([len(by_object[oid]) for oid in annotated])))
        epochs *= per_set
    if len(images) < 2:
        raise ConfigError(f"supervised baseline k = {settings.k}: needs ≥ 2 training images, got {len(images)}")
    model, history = train_supervised(images, rotations, config, settings, epochs,
                                      f"supervised {settings.k}: train")
    trained = time.time() - t0
    bench = bench or TestBench(ws, params)
    t1 = time.time()
    hyps = predict_supervised(model, bench.crops(camera), settings, config.image_size)
    metrics, rows, errors = bench.score(hyps, protocol)
    outcome = ProtocolOutcome(metrics, rows, errors, {"train_s": round(trained, 2),
                                                      "evaluate_s": round(time.time() - t1, 2)},
                              {"annotated": len(annotated), "images": int(len(images)), "epochs": epochs,
                               "final_loss": history[-1]["loss"] if history else None})
    if write:
        write_outcome(ws, protocol, outcome, settings.model_dump())
    return outcome


# ------------------------------------------------------------------------------------------------- output
def write_outcome(ws: Workspace, protocol: str, outcome: ProtocolOutcome, settings: dict[str, Any]) -> Path:
    """``artifacts/protocols/<protocol>/``: metrics.json (ProtocolMetrics + timings + settings) and
    predictions.parquet (PredictionRow, no alignment)."""
    out = ws.root / "artifacts" / PROTOCOLS_DIR / protocol
    out.mkdir(parents=True, exist_ok=True)
    write_rows(out / "predictions.parquet", outcome.rows, PredictionRow)
    payload = {"metrics": outcome.metrics.model_dump(mode="json"), "seconds": outcome.seconds,
               "info": outcome.info, "settings": settings}
    atomic_write_text(out / "metrics.json", json.dumps(payload, indent=2, default=float))
    return out / "metrics.json"

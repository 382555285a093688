"""Joint training of the encoder Φ and Y instance neural meshes (paper §3.2–3.3).

:func:`train_neural_meshes` is a pure function: images, their mesh ids and their *nominal* rotations in, a
trained encoder and bank out. It does no file I/O and never sees a ground-truth pose — whatever rotations it
is handed are what it learns from.

One step, for a batch of views shuffled across meshes:
    1. augment: rotate each image by φ ~ U(±inplane_aug_deg) about its centre (white fill), R' = Rz(φ)·R;
       optional colour jitter; optionally a procedural texture behind the object (``background_aug``), a zoom
       (``zoom_aug``) and darker paint (``paint_darken``);
    2. F = Φ(images) (B, d, h, w);
    3. project the icosphere vertices with R' (uv, depth), o_k = precomputed depth-test visibility (in-plane
       rotation does not change depths) ∧ inside the image; f_k = F(p_k) (bilinear, unit norm);
    4. clutter: ``clutter_per_image`` random feature cells wholly outside the rendered silhouette;
    5. loss = L_fg(f, θ_y, o, N_k, clutter bank) + bg_weight·mean(clutter·θ_y); Adam step; LR schedule step;
    6. θ_y ← momentum update with (f, o); the clutter features enter the FIFO bank.
With ``far_view_weight`` < 1 and the views' azimuth changes given, steps 5 and 6 weigh each view by how near
its input camera it lies (meshpose.model.view_weights).

Optionally (``view_check``), after a share of the epochs every view is scored at its pose and at its front/back
twin against its own instance mesh (meshpose.model.view_check); views whose twin wins are left out of the rest of
training, or trained at the twin pose.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F
from pydantic import BaseModel, ConfigDict, Field

from meshpose.geometry.proxy import proxy_normals
from meshpose.model.augment import images_to_tensor, resize_images, rotate_images, zoomed_uv
from meshpose.model.camera import DEFAULT_DISTANCE, VirtualCamera, default_feature_stride
from meshpose.model.encoder import InputTone, MeshPoseEncoder, build_encoder
from meshpose.model.losses import ClutterBank, background_loss, contrastive_vertex_loss, sample_clutter_features
from meshpose.model.neural_mesh import (
    NeuralMeshBank,
    compute_visibility,
    front_facing_visibility,
    make_icosphere,
    momentum_update,
    sample_vertex_features,
    sphere_background_cells,
    twin_vertices,
    vertex_neighbours,
)
from meshpose.model.view_augmenter import ViewAugmenter
from meshpose.model.view_weights import far_view_weights

__all__ = ["TrainConfig", "TrainResult", "train_neural_meshes", "train_with_progress", "extract_features",
           "resolve_device", "make_camera", "lr_schedule_lambda", "finetune_category_mesh"]

ProgressFn = Callable[[int, int, int], None]


class TrainConfig(BaseModel):
    """Hyper-parameters of :func:`train_neural_meshes` (defaults: NeMo's code and the paper)."""

    model_config = ConfigDict(extra="forbid")

    encoder: Literal["resnet18", "resnet50", "resnet_tiny"] = Field(
        "resnet18", description="Backbone of the encoder Φ (torchvision layout; resnet_tiny for CPU presets).")
    encoder_weights: str | None = Field(
        None, description="Optional torchvision-layout state dict (.pth, read with weights_only=True) that "
                          "initialises the backbone, e.g. ImageNet weights; None = random initialisation.")
    d: int = Field(128, ge=1, description="Feature dimension of the encoder output and of the vertex features.")
    stride: int | None = Field(
        None, description="Encoder output stride in pixels (4 or 8); None = 4 for image_size ≤ 128, else 8.")
    image_size: int = Field(128, ge=16, description="Training image side S in pixels; inputs are resized to it.")
    camera_distance: float = Field(DEFAULT_DISTANCE, gt=0, description="Virtual camera distance (object units).")
    camera_focal_px: float | None = Field(
        None, description="Virtual camera focal length in pixels at image_size; None = the icosphere of radius "
                          "0.55 spans 80 % of the image.")
    icosphere_subdivisions: int = Field(3, ge=0, le=6, description="Icosphere subdivisions (3 → 642 vertices).")
    icosphere_radius: float = Field(0.55, gt=0, description="Icosphere radius (object units; covers a unit object).")
    proxy_height: float = Field(
        1.0, gt=0, le=1, description="Height of the neural mesh's proxy over its radius: 1 = the paper's sphere; "
                                     "below 1 a spheroid flattened along the up axis (z), whose silhouette bounds a "
                                     "low object (a car) instead of a disk half empty above and below it. Needs "
                                     "upright frames (orbit_calibration, or the object frame).")
    epochs: int = Field(20, ge=0, description="Passes over all training views.")
    batch_size: int = Field(16, ge=2, description="Views per step (BatchNorm needs ≥ 2).")
    lr: float = Field(1e-4, gt=0, description="Adam learning rate at the start of the schedule.")
    weight_decay: float = Field(1e-4, ge=0, description="Adam weight decay (L2).")
    lr_schedule: Literal["cosine", "step", "constant"] = Field(
        "cosine", description="Per-step cosine decay to lr·lr_min_ratio, or ×0.1 steps at 60 % and 85 % of training.")
    lr_min_ratio: float = Field(0.05, ge=0, le=1, description="Final LR of the cosine schedule as a fraction of lr.")
    temperature: float = Field(0.07, gt=0, description="Softmax temperature of the contrastive loss (κ = 1/T).")
    momentum: float = Field(0.9, ge=0, lt=1, description="Momentum β of the vertex-feature update.")
    neighbour_radius: float = Field(
        0.1, ge=0, description="3-D neighbourhood N_k excluded from the negatives, as a fraction of the icosphere "
                               "radius (NeMo: 0.1 of the unit sphere).")
    twin_negative_weight: float = Field(
        0.0, ge=0, description="Extra weight of each vertex's front/back twin (the vertex turned 180° about up) "
                               "among its negatives: the twin counts 1 + w times in the contrastive denominator, "
                               "so a pose and its half-turn twin score apart. 0 = NeMo's loss.")
    clutter_per_image: int = Field(5, ge=0, description="Background feature cells sampled per image.")
    clutter_bank_size: int = Field(2560, ge=0, description="Size of the FIFO clutter-feature bank.")
    clutter_weight: float = Field(
        0.005, gt=0, description="Clutter negatives enter the softmax as clutter_weight·exp(κ f·c) (NeMo log-offset).")
    bg_weight: float = Field(0.1, ge=0, description="Weight of the background loss mean(clutter·θ).")
    visibility: Literal["depth", "front_facing"] = Field(
        "depth", description="'depth': the paper's rendered depth test; 'front_facing': analytic, renderer-free "
                             "test valid for the convex icosphere.")
    visibility_tau: float = Field(
        0.05, gt=0, description="τ_r of the depth test (object units along the axis); ≈ 0.1 for 'feature' renders.")
    visibility_render: Literal["image", "feature"] = Field(
        "image", description="Resolution of the depth map rendered (once per view) for the visibility test.")
    inplane_aug_deg: float = Field(15.0, ge=0, le=180, description="In-plane rotation augmentation range (±deg).")
    zoom_aug: float = Field(
        0.0, ge=0, le=0.5, description="Zoom augmentation: each view zoomed about its centre by a factor log-uniform "
                                       "in [1/(1 + z), 1 + z], the projected vertices moved with it (labels exact), "
                                       "so the features tolerate a box crop's scale error; 0 = off (the paper).")
    color_jitter: float = Field(0.0, ge=0, le=1, description="Brightness/contrast/colour jitter strength (0 = off).")
    paint_darken: float = Field(
        0.0, ge=0, le=1, description="Probability that a view's paint is darkened (meshpose.model.augment."
                                     "darkened_paint: its paint pixels times a ratio log-uniform in [0.1, 1]), so "
                                     "light training cars teach the encoder dark ones too; 0 = off (the paper).")
    far_view_weight: float = Field(
        1.0, ge=0, le=1, description="Weight of a generated view opposite its input camera (|Δaz| = 180°) in the "
                                     "contrastive loss and the mesh's momentum update; views weigh w + (1 − w)·"
                                     "cos²(Δaz/2) (meshpose.model.view_weights): the generator's far views are its "
                                     "least reliable. 1 = every view alike (the paper).")
    input_tone: InputTone = Field(
        "linear", description="The encoder's input tone (meshpose.model.encoder.tone_mapped), kept in its checkpoint: "
                              "'linear' = the paper; 'log' = log units, in which shading shows as much on black "
                              "paint as on white.")
    background_aug: float = Field(
        0.0, ge=0, le=1, description="Probability that a view is composited over a random procedural texture "
                                     "(meshpose.model.backgrounds); 0 = the paper's white views.")
    background_textures: int = Field(256, ge=1, description="Procedural textures generated for background_aug.")
    foreground_head_steps: int = Field(
        300, ge=0, description="merge and upper_bound: Adam steps of the foreground head fitted on the finished "
                               "model's frozen features of its training views over textures "
                               "(meshpose.model.foreground_head; evaluate's feature_masks uses it for photos "
                               "segment rejected); 0 = no head.")
    view_check: Literal["none", "drop", "twin"] = Field(
        "none", description="Front/back self-check of the views after view_check_after of the epochs "
                           "(meshpose.model.view_check): 'drop' leaves out the views whose 180°-about-up twin pose "
                           "fits their instance mesh better than their own, 'twin' trains them at the twin pose; "
                           "'none' = the paper. (Not 'off': YAML reads that as false.)")
    view_check_after: float = Field(0.5, gt=0, lt=1, description="Share of the epochs trained before the check.")
    input_photo: bool = Field(False, description="Train on each instance's segmented input photo too, as one more "
                                                 "view at its input camera's pose (Δaz = Δel = 0): the photo's own "
                                                 "looks beside the generator's (the stages that stack the views "
                                                 "read it; the upper bound gets it at its true pose).")
    seed: int = Field(0, description="Seed of weights, bank init, shuffling and augmentation.")
    device: str = Field("auto", description="'auto' (CUDA when available), 'cpu', 'cuda', 'cuda:1', ...")
    deterministic: bool = Field(True, description="torch.use_deterministic_algorithms during training on CPU.")

    def resolved_stride(self) -> int:
        return self.stride if self.stride is not None else default_feature_stride(self.image_size)

    def for_run(self, master_seed: int, master_device: str, **overrides) -> TrainConfig:
        """These settings as one pipeline run uses them: the master seed folded into ``seed``
        (master·7919 + seed), ``device`` 'auto' replaced by the run's; a plain TrainConfig (a subclass's extra
        keys dropped), with ``overrides`` applied."""
        values = {name: getattr(self, name) for name in TrainConfig.model_fields}
        values["seed"] = master_seed * 7919 + self.seed
        if self.device == "auto":
            values["device"] = master_device
        return TrainConfig(**(values | overrides))


@dataclass
class TrainResult:
    """Output of :func:`train_neural_meshes`.

    Attributes:
        encoder: the trained Φ, in eval mode, on the training device.
        bank: :class:`NeuralMeshBank`; ``bank.features`` (Y, K, d) float32 unit rows, mesh frames.
        vertices: (K, 3) float32 numpy, icosphere vertices (mesh frame, object units).
        faces: (F, 3) int64 numpy.
        camera: the :class:`VirtualCamera` the views were interpreted with (use it in merge / evaluate).
        history: one dict per epoch: epoch, loss, fg_loss, bg_loss, lr (at the epoch's end), seconds,
            images_per_s, visible_per_view, views (trained this epoch).
        clutter_bank: the final clutter FIFO.
        view_scores: (N, 2) float32 [own pose, twin pose] scores of the view check, or None when it did not run.
        view_flags: (N,) bool, True where the twin won (the view was dropped or turned), or None.
    """

    encoder: MeshPoseEncoder
    bank: NeuralMeshBank
    vertices: np.ndarray
    faces: np.ndarray
    camera: VirtualCamera
    history: list[dict] = field(default_factory=list)
    clutter_bank: ClutterBank | None = None
    view_scores: np.ndarray | None = None
    view_flags: np.ndarray | None = None

    @property
    def features(self) -> torch.Tensor:
        """(Y, K, d) vertex features."""
        return self.bank.features

    def model_settings(self, config: TrainConfig, category: str | None, frame: str):
        """The ``schemas.model.ModelSettings`` stored with the trained encoder: architecture, camera, mesh."""
        from schemas.model import ModelSettings

        cam = self.camera
        return ModelSettings(encoder=config.encoder, d=int(self.encoder.out_dim), stride=int(cam.feature_stride),
                             image_size=int(cam.image_size), focal_px=float(cam.focal_px),
                             distance=float(cam.distance), icosphere_radius=config.icosphere_radius,
                             icosphere_subdivisions=config.icosphere_subdivisions,
                             proxy_height=config.proxy_height, input_tone=self.encoder.tone, category=category,
                             frame=frame)


def resolve_device(device: str) -> torch.device:
    """'auto' → cuda if available else cpu; anything else is passed to ``torch.device``."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


def make_camera(config: TrainConfig, stride: int | None = None) -> VirtualCamera:
    """The virtual camera of a training config (``stride`` overrides the config's, e.g. a given encoder's)."""
    return VirtualCamera(image_size=config.image_size, focal_px=config.camera_focal_px,
                         distance=config.camera_distance, feature_stride=stride or config.resolved_stride())


def lr_schedule_lambda(config: TrainConfig, total_steps: int) -> Callable[[int], float]:
    """``LambdaLR`` factor of step (0-based) for ``config.lr_schedule`` over ``total_steps``: per-step cosine from 1
    to ``lr_min_ratio``, ×0.1 at 60 % and 85 % of training, or constant 1."""
    if config.lr_schedule == "constant" or total_steps <= 1:
        return lambda step: 1.0
    if config.lr_schedule == "step":
        milestones = (int(0.6 * total_steps), int(0.85 * total_steps))
        return lambda step: 0.1 ** sum(step >= m for m in milestones)
    lo = config.lr_min_ratio
    return lambda step: lo + (1.0 - lo) * 0.5 * (1.0 + math.cos(math.pi * min(step, total_steps) / total_steps))


def _batches(num: int, batch_size: int, generator: torch.Generator) -> list[torch.Tensor]:
    """Shuffled index batches; a final batch of one view is dropped (BatchNorm), it is reshuffled next epoch."""
    perm = torch.randperm(num, generator=generator)
    chunks = list(perm.split(batch_size))
    if len(chunks) > 1 and len(chunks[-1]) < 2:
        chunks.pop()
    return chunks


@torch.no_grad()
def _precompute_visibility(bank: NeuralMeshBank, rotations: torch.Tensor, camera: VirtualCamera,
                           config: TrainConfig, device: torch.device, chunk: int = 32):
    """Depth-test visibility (N, K) bool and silhouette cell coverage (N, h, w) float16, for the given rotations.

    Both are computed once: an in-plane rotation about the optical axis leaves every depth unchanged, so o_k
    only needs the inside-image check per augmented view, and the coverage map is rotated with the image.
    """
    vertices, faces = bank.vertices.to(device), bank.faces.to(device)
    render = camera.image_size if config.visibility_render == "image" else camera.feature_size
    cell = render // camera.feature_size if render % camera.feature_size == 0 else None
    visible, coverage = [], []
    for start in range(0, rotations.shape[0], chunk):
        R = rotations[start:start + chunk].to(device)
        vis = compute_visibility(vertices, faces, R, camera, tau=config.visibility_tau, render_size=render)
        visible.append(vis.visible)
        sil = vis.silhouette[:, None].float()
        if cell:
            cov = F.avg_pool2d(sil, cell)
        else:
            cov = F.adaptive_avg_pool2d(sil, camera.feature_size)
        coverage.append(cov[:, 0].half())
    return torch.cat(visible), torch.cat(coverage)


def train_neural_meshes(
    images: np.ndarray,
    mesh_ids: np.ndarray,
    rotations: np.ndarray,
    config: TrainConfig | None = None,
    num_meshes: int | None = None,
    encoder: MeshPoseEncoder | None = None,
    bank: NeuralMeshBank | None = None,
    progress: ProgressFn | None = None,
    view_azimuths_deg: np.ndarray | None = None,
) -> TrainResult:
    """Train one encoder and Y neural meshes jointly on posed views.

    Args:
        images: (N, H, W, 3) uint8 RGB views (crops on white); resized to ``config.image_size`` if needed.
        mesh_ids: (N,) int64 in [0, Y), the instance mesh of each view.
        rotations: (N, 3, 3) float32, mesh frame → camera (the views' rotations, PASCAL3D+ convention).
        config: :class:`TrainConfig` (defaults if None).
        num_meshes: Y; default ``bank.num_meshes`` or ``max(mesh_ids) + 1``.
        encoder: continue training this encoder (its ``stride`` and ``out_dim`` win over the config's).
        bank: continue training these meshes (its geometry wins over the config's icosphere); updated in place.
        progress: called as ``progress(epoch, step, total)`` after each step (epoch 0-based, step 1-based of
            ``total`` steps in the epoch).
        view_azimuths_deg: optional (N,) float, each view's azimuth change Δaz from its set's input camera
            (degrees; 0 for a photo): with ``config.far_view_weight`` < 1 the views are weighted by
            :func:`meshpose.model.view_weights.far_view_weights`; None = every view weighs 1.
    Returns:
        :class:`TrainResult` (encoder in eval mode).
    """
    config = config or TrainConfig()
    images = resize_images(np.asarray(images), config.image_size)
    mesh_ids_np = np.asarray(mesh_ids, dtype=np.int64).reshape(-1)
    rotations_np = np.asarray(rotations, dtype=np.float32)
    n = images.shape[0]
    if mesh_ids_np.shape != (n,) or rotations_np.shape != (n, 3, 3):
        raise ValueError(f"need mesh_ids ({n},) and rotations ({n}, 3, 3), got {mesh_ids_np.shape}, "
                         f"{rotations_np.shape}")
    if n == 1 and config.epochs > 0:
        raise ValueError("training needs at least 2 views (BatchNorm batches of ≥ 2)")
    if n and mesh_ids_np.min() < 0:
        raise ValueError("mesh_ids must be ≥ 0")
    view_weights = None
    if view_azimuths_deg is not None and config.far_view_weight < 1.0:
        view_weights = far_view_weights(view_azimuths_deg, config.far_view_weight)
        if view_weights.shape != (n,):
            raise ValueError(f"need view_azimuths_deg ({n},), got {np.shape(view_azimuths_deg)}")
    if num_meshes is None:
        num_meshes = bank.num_meshes if bank is not None else int(mesh_ids_np.max(initial=-1)) + 1
    if n and mesh_ids_np.max() >= num_meshes:
        raise ValueError(f"mesh id {int(mesh_ids_np.max())} out of range for {num_meshes} meshes")

    device = resolve_device(config.device)
    restore_det = (torch.are_deterministic_algorithms_enabled(),
                   torch.is_deterministic_algorithms_warn_only_enabled())
    use_det = config.deterministic and device.type == "cpu"
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(config.seed)
        try:
            if use_det:
                torch.use_deterministic_algorithms(True, warn_only=True)
            return _train(images, mesh_ids_np, rotations_np, config, num_meshes, encoder, bank, progress, device,
                          view_weights)
        finally:
            if use_det:
                torch.use_deterministic_algorithms(restore_det[0], warn_only=restore_det[1])


def _train(images, mesh_ids_np, rotations_np, config, num_meshes, encoder, bank, progress, device,
           view_weights: np.ndarray | None) -> TrainResult:
    gen = torch.Generator().manual_seed(config.seed)
    if encoder is None:
        encoder = build_encoder(config.encoder, d=config.d, stride=config.resolved_stride(),
                                weights=config.encoder_weights, tone=config.input_tone)
    # channels-last convolutions are about 20 % faster on the CPU (oneDNN), and no slower on a GPU
    encoder = encoder.to(device).to(memory_format=torch.channels_last)
    camera = make_camera(config, stride=encoder.stride)
    if bank is None:
        vertices, faces = make_icosphere(config.icosphere_subdivisions, config.icosphere_radius, config.proxy_height)
        bank = NeuralMeshBank(num_meshes, vertices, faces, d=encoder.out_dim, seed=config.seed)
    if bank.dim != encoder.out_dim:
        raise ValueError(f"bank features have d={bank.dim}, the encoder outputs d={encoder.out_dim}")
    bank = bank.to(device)
    vertices = bank.vertices
    sphere_radius = float(vertices.norm(dim=1).max())
    neighbours = vertex_neighbours(vertices, config.neighbour_radius * sphere_radius)
    twins = twin_vertices(vertices) if config.twin_negative_weight > 0 else None
    clutter_bank = ClutterBank(config.clutter_bank_size, encoder.out_dim).to(device)

    images_t = torch.from_numpy(np.ascontiguousarray(images))  # (N, S, S, 3) uint8, CPU
    mesh_ids_t = torch.from_numpy(mesh_ids_np)
    rotations_t = torch.from_numpy(rotations_np).clone()  # the view check may turn some; the caller's stay
    weights_t = None if view_weights is None else torch.from_numpy(view_weights)
    n = images_t.shape[0]

    if config.visibility == "depth" and n:
        visible_all, coverage_all = _precompute_visibility(bank, rotations_t, camera, config, device)
        static_background = None
    else:
        visible_all = coverage_all = None
        static_background = sphere_background_cells(camera, sphere_radius, device=device)
        normals = proxy_normals(vertices)  # fitted once: the geometry does not change during training

    augmenter = ViewAugmenter(images, config, device)

    optimizer = torch.optim.Adam(encoder.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    steps_per_epoch = len(_batches(n, config.batch_size, torch.Generator().manual_seed(0))) if n else 0
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer,
                                                  lr_schedule_lambda(config, config.epochs * steps_per_epoch))

    history: list[dict] = []
    active = torch.arange(n)  # the views trained on (all, until a view check drops some)
    check_epoch = _view_check_epoch(config) if n else None
    view_scores = view_flags = None
    encoder.train()
    for epoch in range(config.epochs):
        if epoch == check_epoch:
            view_scores, view_flags = _check_views(encoder, images_t, rotations_t, mesh_ids_t, bank, camera, config)
            flagged = torch.from_numpy(view_flags)
            if config.view_check == "drop" and int((~flagged).sum()) >= 2:
                active = torch.arange(n)[~flagged]
            elif config.view_check == "twin" and flagged.any():
                from meshpose.model.view_check import twin_rotations

                rotations_t[flagged] = twin_rotations(rotations_t[flagged])
                if visible_all is not None:
                    turned = flagged.to(device)
                    visible_all[turned], coverage_all[turned] = _precompute_visibility(
                        bank, rotations_t[flagged], camera, config, device)
            encoder.train()
        t0 = time.perf_counter()
        sums = {"loss": 0.0, "fg_loss": 0.0, "bg_loss": 0.0, "visible": 0.0}
        seen = 0
        batches = [active[b] for b in _batches(len(active), config.batch_size, gen)]
        for step, idx in enumerate(batches):
            b = len(idx)
            batch = augmenter(idx, rotations_t[idx], gen)
            x, R, angles, zooms = batch.images, batch.rotations, batch.angles, batch.zooms
            ids = mesh_ids_t[idx].to(device)
            weights = None if weights_t is None else weights_t[idx].to(device)

            feature_map = encoder(x.contiguous(memory_format=torch.channels_last))
            uv = zoomed_uv(camera.project(vertices, R)[0], zooms, camera.principal)
            if visible_all is not None:
                visible = visible_all[idx.to(device)] & camera.inside_image(uv)
                coverage = coverage_all[idx.to(device)].float()
                if config.inplane_aug_deg > 0 or zooms is not None:
                    scale = None if zooms is None else zooms.to(device)
                    coverage = rotate_images(coverage[:, None], angles, fill=0.0, scale=scale)[:, 0]
                background = coverage <= 1e-3
            else:
                visible = front_facing_visibility(vertices, R, camera, normals)
                background = static_background.expand(b, *static_background.shape)
            vertex_feats = sample_vertex_features(feature_map, uv, camera)
            theta = bank.features[ids]
            if config.clutter_per_image > 0:
                clutter, valid = sample_clutter_features(feature_map, background, config.clutter_per_image, gen)
            else:
                clutter = feature_map.new_zeros(b, 0, encoder.out_dim)
                valid = torch.zeros(b, 0, dtype=torch.bool, device=device)
            fg = contrastive_vertex_loss(vertex_feats, theta, visible, neighbours, clutter_bank.features,
                                         temperature=config.temperature, clutter_weight=config.clutter_weight,
                                         twins=twins, twin_weight=config.twin_negative_weight,
                                         view_weights=weights)
            bg = background_loss(clutter, theta, valid, weight=config.bg_weight) if clutter.shape[1] else fg * 0.0
            loss = fg + bg

            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            scheduler.step()
            # a view of weight w moves its mesh as w of a view would
            momentum_update(bank, ids, vertex_feats.detach(),
                            visible if weights is None else visible * weights[:, None], beta=config.momentum)
            clutter_bank.push(clutter.detach()[valid])

            sums["loss"] += float(loss.detach()) * b
            sums["fg_loss"] += float(fg.detach()) * b
            sums["bg_loss"] += float(bg.detach()) * b
            sums["visible"] += float(visible.sum())
            seen += b
            if progress is not None:
                progress(epoch, step + 1, len(batches))
        seconds = time.perf_counter() - t0
        history.append({
            "epoch": epoch,
            "loss": sums["loss"] / max(seen, 1),
            "fg_loss": sums["fg_loss"] / max(seen, 1),
            "bg_loss": sums["bg_loss"] / max(seen, 1),
            "lr": optimizer.param_groups[0]["lr"],
            "seconds": seconds,
            "images_per_s": seen / seconds if seconds > 0 else float("nan"),
            "visible_per_view": sums["visible"] / max(seen, 1),
            "views": seen,
        })
    encoder.eval()
    return TrainResult(encoder=encoder, bank=bank, vertices=bank.vertices.cpu().numpy(),
                       faces=bank.faces.cpu().numpy(), camera=camera, history=history, clutter_bank=clutter_bank,
                       view_scores=view_scores, view_flags=view_flags)


def _view_check_epoch(config: TrainConfig) -> int | None:
    """The epoch before which the view check runs (at least one epoch trained before, one after), or None."""
    if config.view_check == "none" or config.epochs < 2:
        return None
    return min(max(1, round(config.view_check_after * config.epochs)), config.epochs - 1)


def _check_views(encoder, images_t, rotations_t, mesh_ids_t, bank, camera, config, chunk: int = 64):
    """(scores (N, 2) float32 [own, twin], flags (N,) bool twin > own) of every view against its own mesh."""
    from meshpose.model.view_check import view_twin_scores

    own, twin = [], []
    for start in range(0, len(images_t), chunk):
        stop = start + chunk
        maps = extract_features(encoder, images_t[start:stop].numpy(), batch_size=chunk,
                                image_size=config.image_size, out_device="cpu")
        o, t = view_twin_scores(maps, rotations_t[start:stop], mesh_ids_t[start:stop],
                                bank.features.detach().cpu(), bank.vertices.cpu(), camera)
        own.append(o)
        twin.append(t)
    scores = np.stack([np.concatenate(own), np.concatenate(twin)], 1)
    return scores, scores[:, 1] > scores[:, 0]


def train_with_progress(images, mesh_ids, rotations, config: TrainConfig, description: str, **kwargs) -> TrainResult:
    """:func:`train_neural_meshes` with a progress bar named ``description`` (one tick per step)."""
    from meshpose.progress import progress_bar

    steps_per_epoch = -(-len(images) // config.batch_size)
    with progress_bar(description, total=max(1, steps_per_epoch * config.epochs)) as advance:
        return train_neural_meshes(images, mesh_ids, rotations, config,
                                   progress=lambda epoch, step, total: advance(), **kwargs)


def finetune_category_mesh(images, rotations, features, vertices, faces, encoder: MeshPoseEncoder,
                           config: TrainConfig, description: str, view_azimuths_deg: np.ndarray | None = None
                           ) -> tuple[torch.Tensor, MeshPoseEncoder]:
    """Keep training one category mesh and the encoder on posed views (merge's fine-tune).

    images (N, S, S, 3) uint8; rotations (N, 3, 3) category frame → camera; features (K, d) the mesh's start;
    vertices (K, 3), faces (F, 3) its icosphere; view_azimuths_deg: as :func:`train_neural_meshes`. Returns
    (features (K, d) float32 CPU, the encoder)."""
    features = torch.as_tensor(features, dtype=torch.float32)
    bank = NeuralMeshBank(1, vertices, faces, d=features.shape[-1], features=features[None])
    result = train_with_progress(images, np.zeros(len(images), np.int64), rotations, config, description,
                                 encoder=encoder.train(), bank=bank, view_azimuths_deg=view_azimuths_deg)
    return result.features[0].detach().cpu().float(), result.encoder


@torch.no_grad()
def extract_features(encoder: MeshPoseEncoder, images, batch_size: int = 32, image_size: int | None = None,
                     out_device: torch.device | str | None = None) -> torch.Tensor:
    """Feature maps of a set of images, in eval mode (the encoder's mode is restored afterwards).

    Args:
        encoder: a :class:`MeshPoseEncoder` (any device).
        images: (N, H, W, 3) uint8 RGB numpy array (resized to ``image_size`` if given), or a
            (N, 3, S, S) float tensor in [0, 1].
        batch_size: images per forward pass.
        image_size: optional side to resize uint8 images to (the training ``config.image_size``).
        out_device: where the result lives; default the encoder's device.
    Returns:
        (N, d, S/stride, S/stride) float32, unit norm over d.
    """
    device = next(encoder.parameters()).device
    out_device = torch.device(out_device) if out_device is not None else device
    was_training = encoder.training
    encoder.eval()
    try:
        if isinstance(images, torch.Tensor) and images.dtype.is_floating_point:
            source, to_tensor = images, (lambda chunk: chunk.to(device, torch.float32))
        else:
            source = np.asarray(images)
            if image_size is not None:
                source = resize_images(source, image_size)
            to_tensor = lambda chunk: images_to_tensor(chunk, device)  # noqa: E731
        outputs = [encoder(to_tensor(source[i:i + batch_size])).to(out_device)
                   for i in range(0, len(source), batch_size)]
    finally:
        encoder.train(was_training)
    if not outputs:
        return torch.zeros(0, encoder.out_dim, 0, 0, device=out_device)
    return torch.cat(outputs)

"""Stage `merge`: align the instance meshes and merge them into one category mesh (the paper's merging step).

For each mesh i: R* = R_category_from_i by a rotation search over its vertex features; merged when the aligned
feature distance is below τ_merge; then the category mesh keeps training on the merged instances' views with
poses P'_n = P_n·R*ᵀ (the paper's P_n·R*, see meshpose.model.merge.compose_view_rotations), with train's view
check applied (its flagged views left out or turned, as train did). With ``hull_alignment`` the front/back of
every merged alignment is decided again by the instances' carved visual hulls ('flips'), and optionally each
alignment is refined by registering its hull onto the anchor's ('register'), before the features are averaged
again (meshpose.model.hull_alignment). With ``level_frame`` the finished model is turned so that the merged
instances' mean up is its up (meshpose.model.merge.levelling_rotation). Writes a category
model folder (``schemas.model``; with the merged instances' carved hulls, their input photos' cameras in the
category frame for the search's elevation prior, and a foreground head fitted on the merged instances' views,
``train.foreground_head_steps``): evaluate scores it, ``pipeline predict`` uses it. Like train,
it never reads ground truth.
"""

from __future__ import annotations

import time
from typing import Any, ClassVar, Literal

import numpy as np
import torch
from pydantic import Field

from meshpose.geometry.pose import geodesic_distance
from meshpose.inference.model import load_encoder, save_category_model
from meshpose.model.foreground_head import fit_foreground_head
from meshpose.model.hull_alignment import front_back_asymmetry, hull_aligned, hulls_tell_front_from_back
from meshpose.model.merge import MergeSettings, category_from_alignments, compose_view_rotations, levelling_rotation
from meshpose.model.orbit_calibration import view_silhouettes
from meshpose.model.trainer import TrainConfig, finetune_category_mesh
from meshpose.model.visual_hull import hull_points
from schemas.manifest import StageManifest
from schemas.merge import AlignmentRow
from schemas.parquet import write_rows
from stages.base import (
    BaseConfig,
    ConfigError,
    StageConfig,
    StageResult,
    Workspace,
    finish_stage,
    section_as,
    set_threads,
)
from stages.catalog.images import input_photos
from stages.catalog.models import instance_meshes
from stages.catalog.training_views import calibration, input_camera_rotation, stack_views, view_checks
from stages.catalog.views import view_sets

STAGE = "merge"


class Config(StageConfig, MergeSettings):
    """params.yaml `merge`: the merge (meshpose.model.merge.MergeSettings) and its anchor."""

    SECTION: ClassVar[str] = STAGE
    anchor: int | None = Field(None, ge=0, description="anchor mesh index; None = drawn from the seed (paper)")
    hull_alignment: Literal["none", "flips", "register"] = Field(
        "none", description="'flips': decide each merged alignment's front/back (as is, or turned 180° about up) "
                            "by ICP of the instances' carved visual hulls (meshpose.model.hull_alignment) instead "
                            "of trusting the features; 'register': also refine each alignment by ICP of its hull "
                            "onto the anchor's; 'none' = the paper, and the choice for aeroplanes, whose instances "
                            "differ too much for the hulls' verdicts (BENCHMARKS.md). Gated by hull_min_asymmetry")
    level_frame: bool = Field(
        True, description="turn the finished category model (vertices, hulls, alignments) so that the merged "
                           "instances' mean up axis is its up (meshpose.model.merge.levelling_rotation): the "
                           "anchor's frame is upright only up to its own orbit-calibration error, the mean of the "
                           "instances' averages it out")
    hull_min_asymmetry: float = Field(
        0.03, ge=0.0, description="hull_alignment acts only when the instances' hulls can tell front from back: the "
                                  "median over merged instances of front_back_asymmetry (each hull carved from its "
                                  "even and its odd views, how much better they fit as they are than turned 180°) "
                                  "must reach this; below it (a front/back symmetric shape such as a bus, ~0.01; "
                                  "cars ~0.07) the features' alignments are kept. 0 = always act")


def run(params: dict[str, Any], ws: Workspace, shard: str | None = None) -> StageManifest:
    started = time.time()
    base, cfg = BaseConfig.from_params(params), Config.from_params(params)
    train_cfg = section_as(params, "train", TrainConfig)
    set_threads(base)
    out = ws.stage_dir(STAGE)
    meshes = instance_meshes(ws)
    instances = meshes.instances
    encoder, settings = load_encoder(meshes.encoder_path)
    num = len(instances)
    anchor = cfg.anchor if cfg.anchor is not None else int(np.random.default_rng([base.seed, 5]).integers(num))
    if anchor >= num:
        raise ConfigError(f"merge.anchor = {anchor}: only {num} instance meshes")
    merged = cfg.merge(meshes.vertices, meshes.features, anchor)
    features = merged.category_features.detach().cpu().float()
    rotations = np.asarray(merged.R_anchor_from_i, np.float64)
    turned, refined_deg, asymmetry = np.zeros(num, bool), np.zeros(num), np.full(num, np.nan)
    hulls_used, median_asymmetry = False, float("nan")
    # the hulls are carved whatever hull_alignment says: the model keeps them for the search's silhouette term
    hulls, asymmetry = instance_hulls(ws, meshes, settings, merged.merged,
                                      measure_asymmetry=cfg.hull_alignment != "none")
    if cfg.hull_alignment != "none":
        hulls_used, median_asymmetry = hulls_tell_front_from_back(asymmetry, cfg.hull_min_asymmetry)
        if hulls_used:
            rotations, turned, refined_deg = hull_aligned(hulls, rotations, anchor,
                                                          register=cfg.hull_alignment == "register")
    if turned.any() or refined_deg.any():
        features = category_from_alignments(meshes.vertices, meshes.features, rotations, merged.merged,
                                            anchor).detach().cpu().float()
    chosen = [inst for inst in instances if merged.merged[inst.mesh_index]]
    features, encoder = finetune_category(ws, base, train_cfg, cfg.finetune_epochs, meshes, chosen, rotations,
                                          features, encoder)
    level = levelling_rotation(rotations, merged.merged) if cfg.level_frame else np.eye(3)
    rotations = level @ rotations          # a rigid change of the category frame: the features stay on their vertices
    vertices = (np.asarray(meshes.vertices, np.float64) @ level.T).astype(np.float32)   # the identity: exact
    category_hulls = [hulls[i] @ rotations[i].T for i in np.flatnonzero(merged.merged)]
    head = None
    if train_cfg.foreground_head_steps:
        sets = view_sets(ws)
        head = fit_foreground_head(encoder, np.concatenate([sets[inst.object_id].images(ws) for inst in chosen]),
                                   steps=train_cfg.foreground_head_steps, seed=base.seed)
    outputs = save_category_model(out, encoder, settings.model_copy(update={"frame": "learned"}), vertices,
                                  meshes.faces, features.numpy(), meshes.clutter, category_hulls,
                                  photo_rotations(ws, chosen, rotations), head)
    rows = [AlignmentRow(object_id=inst.object_id, mesh_index=inst.mesh_index,
                         rotation=rotations[inst.mesh_index].ravel().tolist(),
                         score=float(merged.scores[inst.mesh_index]),
                         feature_distance=float(merged.feature_distances[inst.mesh_index]),
                         merged=bool(merged.merged[inst.mesh_index]),
                         hypothesis=_hypothesis_rank(merged.hypothesis_won[inst.mesh_index]),
                         hull_flipped=bool(turned[inst.mesh_index]),
                         hull_registration_deg=float(refined_deg[inst.mesh_index]),
                         hull_asymmetry=(float(asymmetry[inst.mesh_index])
                                         if np.isfinite(asymmetry[inst.mesh_index]) else None))
            for inst in instances]
    write_rows(out / "alignments.parquet", rows, AlignmentRow)
    result = StageResult(inputs=[ws.stage_dir("train") / "meshes.npz", meshes.encoder_path],
                         outputs=[*outputs, out / "alignments.parquet"])
    result.counts = {"instances": num, "merged": int(np.sum(merged.merged)), "anchor": anchor,
                     "hull_flipped": int(turned.sum()), "hulls_used": int(hulls_used)}
    if cfg.level_frame:
        result.counts["levelled_x10deg"] = round(10 * float(np.degrees(geodesic_distance(level, np.eye(3)))))
    if np.isfinite(median_asymmetry):
        result.counts["hull_asymmetry_x1000"] = round(1000 * median_asymmetry)
    return finish_stage(ws, STAGE, {"base": base.model_dump(), STAGE: cfg.model_dump(),
                                    "train": params.get("train", {})}, result, started,
                        {"alignments": AlignmentRow.SCHEMA_VERSION})


def photo_rotations(ws: Workspace, chosen: list, rotations: np.ndarray) -> np.ndarray:
    """(M, 3, 3) float64 the chosen instances' input photos' cameras in the category frame (category frame →
    camera), the search's elevation prior: each view set's input camera (train's calibration, else nominal)
    turned by the instance's alignment, P·R*ᵀ. rotations: (Y, 3, 3) R_category_from_i by mesh index."""
    calibrated = calibration(ws)
    if not chosen:
        return np.zeros((0, 3, 3))
    return np.concatenate([compose_view_rotations(
        input_camera_rotation(None if calibrated is None else calibrated[inst.object_id]),
        rotations[inst.mesh_index]) for inst in chosen])


def instance_hulls(ws: Workspace, meshes, settings, merged: np.ndarray, measure_asymmetry: bool = True
                   ) -> tuple[list[np.ndarray], np.ndarray]:
    """Each merged instance's visual hull, carved from its views' silhouettes at its training poses (train's orbit
    calibration when it ran, else the nominal poses; all views, train's view check aside) with the virtual
    camera of ``settings`` (the encoder's ``ModelSettings``), and how far it tells front from back
    (``hull_alignment.front_back_asymmetry``, when ``measure_asymmetry``). merged: (Y,) bool.

    Returns:
        Y arrays (P_i, 3) float64 in the instance frames (empty for the meshes not merged), and (Y,) float64
        asymmetries (NaN for those, and all NaN without ``measure_asymmetry``).
    """
    sets = view_sets(ws)
    calibrated = calibration(ws)
    hulls = [np.zeros((0, 3))] * len(merged)
    asymmetry = np.full(len(merged), np.nan)
    camera = (settings.image_size, settings.focal_px, settings.distance)
    for inst in meshes.instances:
        if merged[inst.mesh_index]:
            images, _, view_rotations, _ = stack_views(ws, [sets[inst.object_id]], calibrated)
            masks = view_silhouettes(images)
            hulls[inst.mesh_index] = hull_points(masks, view_rotations, *camera)
            if measure_asymmetry:
                asymmetry[inst.mesh_index] = front_back_asymmetry(masks, view_rotations, *camera)
    return hulls, asymmetry


def finetune_category(ws: Workspace, base: BaseConfig, train_cfg: TrainConfig, epochs: int, meshes,
                      chosen: list, rotations: np.ndarray, features: torch.Tensor, encoder,
                      label: str = "fine-tune category mesh") -> tuple[torch.Tensor, Any]:
    """Train the category mesh and the encoder further on the chosen instances' views in the category frame.

    Each view's pose is turned into the anchor frame, P'_n = P_n·R*ᵀ (``compose_view_rotations``, applied by
    ``stack_views`` as a frame change); train's view-check verdicts and input photos are used as train used them
    (the category mesh is not checked a second time).

    Args:
        meshes: train's instance meshes (``stages.catalog.models.instance_meshes``); chosen: those of its
            instances to train on (the merged ones). rotations: (Y, 3, 3) float64 R_anchor_from_i by mesh index.
        features: (K, d) float32 unit rows, the category mesh in the anchor frame; encoder: train's encoder.
        epochs: fine-tune epochs (0: nothing is trained).
    Returns:
        (features (K, d) float32, encoder), unchanged when ``epochs`` is 0 or fewer than 2 views (BatchNorm) exist.
    """
    if epochs <= 0 or sum(inst.num_views for inst in chosen) < 2:
        return features, encoder
    sets = view_sets(ws)
    verdicts = view_checks(ws)
    images, _, view_rotations, azimuths = stack_views(
        ws, [sets[inst.object_id] for inst in chosen], calibration(ws),
        frame_change=lambda i: rotations[chosen[i].mesh_index],
        checks=(train_cfg.view_check, verdicts) if verdicts is not None else None,
        photos=input_photos(ws, [inst.object_id for inst in chosen]) if train_cfg.input_photo else None)
    config = train_cfg.for_run(base.seed, base.device, epochs=epochs, view_check="none")
    return finetune_category_mesh(images, view_rotations, features, meshes.vertices, meshes.faces, encoder, config,
                                  label, view_azimuths_deg=azimuths)


def _hypothesis_rank(label: str) -> int:
    digits = "".join(ch for ch in label.split("+")[0] if ch.isdigit())
    return int(digits) if digits else 0

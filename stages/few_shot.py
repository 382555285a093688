"""Stage `few_shot` (optional, run by ``pipeline bench``): the paper's few-shot protocol (Table 1, k ∈ {7, 20, 50}).

"We exploited the annotated images to train the anchor neural mesh while jointly optimizing other neural meshes
with unannotated images" (paper §4.1). The first k training images (image order; the sets are nested, the 7 are
among the 20) are annotated: their rows of prepare's hidden ground truth — only those k rows — give each input
camera's pose (a₀, e₀, θ₀) in the object frame, and their views get rotations on the nominal Zero-1-to-3 orbit from
it (meshpose.model.orbit_calibration.annotated_view_set: the generator's noise stays unknown, as with the real
model). All k view sets train one mesh, the anchor, whose frame is therefore the object frame. The other training
images' view sets (silhouette-calibrated upright instance frames, as in stage train) train their own instance
meshes jointly with the same encoder; they are merged into the anchor (anchor = 0, merge's strategy and
thresholds) and the category mesh is fine-tuned on the anchor's and the merged instances' views. With k ≥ the
number of training images the anchor alone is the category mesh.

Writes a category-model folder (``schemas.model``, frame 'object') and its scores on the test set's known crops
without any alignment: ``metrics.json`` (protocol ``few_shot_<k>``) and ``predictions.parquet``.
"""

from __future__ import annotations

import time
from typing import Any, ClassVar

import numpy as np
from pydantic import Field

from meshpose.geometry.pose import geodesic_distance
from meshpose.inference.model import save_category_model
from meshpose.inference.predictor import PoseEstimator, SearchSettings
from meshpose.metrics import score_protocol, stack_hypotheses
from meshpose.model.merge import MergeSettings
from meshpose.model.orbit_calibration import annotated_view_set, calibrate_view_sets, view_silhouettes
from meshpose.model.trainer import TrainConfig, finetune_category_mesh, make_camera, train_with_progress
from meshpose.model.visual_hull import hulls_by_group
from schemas.manifest import StageManifest
from stages.base import (
    BaseConfig,
    ConfigError,
    StageConfig,
    StageResult,
    Workspace,
    finish_stage,
    record_run_info,
    section_as,
    set_threads,
    write_protocol_outcome,
)
from stages.catalog.test_split import test_set
from stages.catalog.training_views import stack_views
from stages.catalog.truth import annotations
from stages.catalog.views import view_sets

STAGE = "few_shot"


class Config(StageConfig):
    SECTION: ClassVar[str] = STAGE
    k: int = Field(7, ge=1, description="annotated training images (the first k, image order)")
    unannotated: bool = Field(True, description="train the other training images' instance meshes jointly and "
                                                "merge them into the anchor (the paper); false = anchor only")
    rescale: bool = Field(True, description="zoom the annotated views by 1/s, s from their silhouettes at the "
                                            "known poses (as stage train does with its calibration)")
    epochs: int | None = Field(None, ge=1, description="training epochs; None = train.epochs (the merge "
                                                       "fine-tune keeps merge.finetune_epochs)")


def annotated_ids(object_ids: list[str], k: int, stage: str) -> list[str]:
    """The k annotated training images: the first k in image order (nested across k)."""
    ordered = sorted(object_ids)
    if len(ordered) < k:
        raise ConfigError(f"{stage}.k = {k}: only {len(ordered)} training view sets; set prepare.num_train ≥ {k}")
    return ordered[:k]


def run(params: dict[str, Any], ws: Workspace, shard: str | None = None) -> StageManifest:
    started = time.time()
    base, cfg = BaseConfig.from_params(params), Config.from_params(params)
    train_cfg, merge_cfg = section_as(params, "train", TrainConfig), section_as(params, "merge", MergeSettings)
    set_threads(base)
    out = ws.stage_dir(STAGE)
    sets = view_sets(ws)
    annotated = annotated_ids(list(sets), cfg.k, STAGE)
    truth = annotations(ws, annotated)
    config = train_cfg.for_run(base.seed, base.device, **({"epochs": cfg.epochs} if cfg.epochs else {}))
    camera = make_camera(config)
    a_images, a_rot, a_az, scales = [], [], [], {}
    for oid in annotated:
        g = truth[oid]
        views, R, scales[oid] = annotated_view_set(sets[oid].images(ws), sets[oid].deltas_deg,
                                                   (g.azimuth_deg, g.elevation_deg, g.theta_deg), camera, cfg.rescale)
        a_images.append(views)
        a_rot.append(R)
        a_az.append(sets[oid].delta_azimuths_deg)
    a_groups = np.concatenate([np.full(len(v), i) for i, v in enumerate(a_images)])
    a_images, a_rot, a_az = np.concatenate(a_images), np.concatenate(a_rot), np.concatenate(a_az)
    unannotated = [sets[oid] for oid in sets if oid not in set(annotated)] if cfg.unannotated else []
    calibrated = None
    if unannotated and params.get("train", {}).get("orbit_calibration", True):
        by_id = {vs.object_id: vs for vs in unannotated}
        calibrated = calibrate_view_sets(list(by_id), lambda oid: (by_id[oid].images(ws), by_id[oid].deltas_deg),
                                         camera)
    images, mesh_ids, rotations, azimuths = a_images, np.zeros(len(a_images), np.int64), a_rot, a_az
    if unannotated:
        u_images, u_ids, u_rot, u_az = stack_views(ws, unannotated, calibrated)
        images, mesh_ids = np.concatenate([a_images, u_images]), np.concatenate([mesh_ids, u_ids + 1])
        rotations, azimuths = np.concatenate([a_rot, u_rot]), np.concatenate([a_az, u_az])
    trained = train_with_progress(images, mesh_ids, rotations, config, f"few-shot {cfg.k}: train",
                                  num_meshes=1 + len(unannotated), view_azimuths_deg=azimuths)
    info: dict[str, Any] = {"annotated": len(annotated), "unannotated": len(unannotated), "views": int(len(images)),
                            "epochs": config.epochs, "scales": {k: round(v, 3) for k, v in scales.items()}}
    encoder, features = trained.encoder, trained.features.detach().cpu().float()
    if unannotated:
        merged = merge_cfg.merge(trained.vertices, features, anchor=0)
        R_anchor_from = np.asarray(merged.R_anchor_from_i, np.float64)
        chosen = [i for i in range(len(unannotated)) if merged.merged[i + 1]]
        info["merged"] = len(chosen)
        info["anchor_rotation_deg"] = float(np.degrees(geodesic_distance(R_anchor_from[0], np.eye(3))))
        category = merged.category_features.detach().cpu().float()
        if merge_cfg.finetune_epochs > 0:
            m_images, _, m_rot, m_az = stack_views(ws, [unannotated[i] for i in chosen], calibrated,
                                                   frame_change=lambda j: R_anchor_from[chosen[j] + 1]) \
                if chosen else (a_images[:0], None, a_rot[:0], a_az[:0])
            # the anchor's own views are already in the category (= object) frame
            category, encoder = finetune_category_mesh(
                np.concatenate([a_images, m_images]), np.concatenate([a_rot, np.asarray(m_rot, np.float32)]),
                category, trained.vertices, trained.faces, encoder,
                train_cfg.for_run(base.seed, base.device, epochs=merge_cfg.finetune_epochs),
                f"few-shot {cfg.k}: fine-tune", view_azimuths_deg=np.concatenate([a_az, m_az]))
        features = category
    else:
        features = features[0]
    settings = trained.model_settings(config, base.category, "object")
    clutter = trained.clutter_bank.features.detach().cpu().numpy() if trained.clutter_bank is not None else None
    # the annotated view sets' hulls at their annotated poses, for the search's silhouette term
    hulls = hulls_by_group(view_silhouettes(a_images), a_rot, a_groups, camera.image_size, camera.focal_px,
                           camera.distance)
    outputs = save_category_model(out, encoder.eval(), settings, trained.vertices, trained.faces, features.numpy(),
                                  clutter, hulls)
    t0 = time.time()
    tests = test_set(ws, base.category, (params.get("evaluate") or {}).get("max_images"))
    estimator = PoseEstimator.load(out, SearchSettings.from_section(params.get("evaluate")))
    hyps = estimator.estimate_crops(tests.known_crops(estimator.camera), masks=tests.known_masks(estimator.camera))
    metrics, rows, _ = score_protocol(tests.ids, stack_hypotheses(hyps), tests.rotations, f"few_shot_{cfg.k}",
                                      tests.category)
    outputs += write_protocol_outcome(out, metrics, rows, info)
    result = StageResult(outputs=outputs, counts={"annotated": len(annotated), "unannotated": len(unannotated),
                                                  "test_images": len(tests)})
    manifest = finish_stage(ws, STAGE, {"base": base.model_dump(), STAGE: cfg.model_dump(),
                                        "train": params.get("train", {}), "merge": params.get("merge", {})},
                            result, started)
    record_run_info(out, evaluate_s=round(time.time() - t0, 2))
    return manifest

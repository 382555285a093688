"""Stage `supervised` (optional, run by ``pipeline bench``): the supervised baseline with the few-shot protocol's
k annotations — a pose classifier on the encoder's backbone (meshpose.model.supervised), like the paper's
Res50-Generic.

Trained from scratch with train's optimiser settings on the *same data the few-shot anchor gets*: the first k
annotated view sets with their object-frame orbit rotations (``data='views'``; ``data='inputs'`` keeps only each
set's Δ = (0, 0) view, the k annotated images as the generator saw them). Writes ``classifier.pt`` and its scores on
the test set's known crops without any alignment: ``metrics.json`` (protocol ``supervised_<k>``) and
``predictions.parquet``.
"""

from __future__ import annotations

import time
from typing import Any, ClassVar, Literal

import numpy as np
from pydantic import Field

from meshpose.metrics import score_protocol, stack_hypotheses
from meshpose.model.orbit_calibration import annotated_view_set
from meshpose.model.supervised import ClassifierSettings, predict_supervised, save_classifier, train_supervised
from meshpose.model.trainer import TrainConfig, make_camera
from schemas.manifest import StageManifest
from stages.base import (
    BaseConfig,
    ConfigError,
    StageConfig,
    StageResult,
    Workspace,
    finish_stage,
    section_as,
    set_threads,
    write_protocol_outcome,
)
from stages.catalog.test_split import test_set
from stages.catalog.truth import annotations
from stages.catalog.views import view_sets

STAGE = "supervised"


class Config(StageConfig, ClassifierSettings):
    """params `supervised`: the classes (meshpose.model.supervised.ClassifierSettings) and the training data."""

    SECTION: ClassVar[str] = STAGE
    k: int = Field(7, ge=1, description="annotated training images (the same first k as few-shot)")
    data: Literal["views", "inputs"] = Field(
        "views", description="'views': the k annotated view sets with their orbit poses (what the few-shot anchor "
                             "gets); 'inputs': only each set's Δ = (0, 0) view (the k annotated images)")
    epochs: int | None = Field(None, ge=1, description="None = train.epochs; with data='inputs' the epochs are "
                                                       "multiplied so that the number of steps matches 'views'")
    rescale: bool = Field(True, description="zoom the views by 1/s like the few-shot anchor's")


def run(params: dict[str, Any], ws: Workspace, shard: str | None = None) -> StageManifest:
    started = time.time()
    base, cfg = BaseConfig.from_params(params), Config.from_params(params)
    train_cfg = section_as(params, "train", TrainConfig)
    set_threads(base)
    out = ws.stage_dir(STAGE)
    sets = view_sets(ws)
    if len(sets) < cfg.k:
        raise ConfigError(f"{STAGE}.k = {cfg.k}: only {len(sets)} training view sets; set prepare.num_train ≥ {cfg.k}")
    annotated = sorted(sets)[:cfg.k]
    truth = annotations(ws, annotated)
    config = train_cfg.for_run(base.seed, base.device)
    camera = make_camera(config)
    images, rotations = [], []
    for oid in annotated:
        g = truth[oid]
        views, R, _ = annotated_view_set(sets[oid].images(ws), sets[oid].deltas_deg,
                                         (g.azimuth_deg, g.elevation_deg, g.theta_deg), camera, cfg.rescale)
        if cfg.data == "inputs":
            keep = [i for i, r in enumerate(sets[oid].rows)
                    if r.delta_azimuth_deg == 0 and r.delta_elevation_deg == 0][:1]
            views, R = views[keep], R[keep]
        images.append(views)
        rotations.append(R)
    images, rotations = np.concatenate(images), np.concatenate(rotations)
    if len(images) < 2:
        raise ConfigError(f"{STAGE}: k = {cfg.k} gives {len(images)} training image(s); the classifier needs ≥ 2")
    epochs = cfg.epochs or train_cfg.epochs
    if cfg.data == "inputs" and cfg.epochs is None:  # as many steps as with the whole view sets
        epochs *= max(1, round(np.mean([len(sets[oid].rows) for oid in annotated])))
    model, history = train_supervised(images, rotations, config, cfg, epochs, f"supervised {cfg.k}: train")
    out.mkdir(parents=True, exist_ok=True)
    save_classifier(out / "classifier.pt", model, ClassifierSettings.model_validate(
        {k: getattr(cfg, k) for k in ClassifierSettings.model_fields}), config.encoder, config.d,
        config.resolved_stride(), config.image_size)
    tests = test_set(ws, base.category, (params.get("evaluate") or {}).get("max_images"))
    hyps = predict_supervised(model, tests.known_crops(camera), cfg, config.image_size)
    metrics, rows, _ = score_protocol(tests.ids, stack_hypotheses(hyps), tests.rotations, f"supervised_{cfg.k}",
                                      tests.category)
    info = {"annotated": len(annotated), "images": int(len(images)), "epochs": epochs,
            "final_loss": history[-1]["loss"] if history else None}
    outputs = [out / "classifier.pt", *write_protocol_outcome(out, metrics, rows, info)]
    result = StageResult(outputs=outputs, counts={"annotated": len(annotated), "images": int(len(images)),
                                                  "test_images": len(tests)})
    return finish_stage(ws, STAGE, {"base": base.model_dump(), STAGE: cfg.model_dump(),
                                    "train": params.get("train", {})}, result, started)

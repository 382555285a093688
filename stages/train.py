"""Stage `train`: one neural mesh per instance and one shared contrastive encoder (the paper's §3.2–3.3).

Reads only the super-resolved view sets and their requested offsets (Δaz, Δel) — and, with ``input_photo``,
segment's crop of each training photo. Their poses are either the paper's nominal P_m = LookAt(Δaz, Δel)
(P_y = I) or, with ``orbit_calibration`` (the default), Zero-1-to-3's true orbit from each view set's input camera
as estimated from its silhouettes. With ``view_check`` the views whose
front/back twin fits their own mesh better are left out or turned midway (meshpose.model.view_check); the
verdicts go to view_checks.parquet. It never opens ``artifacts/prepare`` or any ``hidden/`` folder: a test runs
it with those gone.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch
from pydantic import Field, field_validator

from meshpose.inference.model import save_encoder
from meshpose.model.orbit_calibration import calibrate_view_sets
from meshpose.model.trainer import TrainConfig, make_camera, train_with_progress
from schemas.manifest import StageManifest
from schemas.npz import write_npz
from schemas.parquet import write_rows
from schemas.train import MESHES_NPZ, CalibrationRow, EpochRow, InstanceMeshRow, ViewCheckRow
from stages.base import (
    BaseConfig,
    ConfigError,
    StageConfig,
    StageResult,
    Workspace,
    check_device,
    finish_stage,
    record_run_info,
    require_usable,
    set_threads,
)
from stages.catalog.images import input_photos
from stages.catalog.training_views import stack_views, view_check_rows
from stages.catalog.views import view_sets

STAGE = "train"


class Config(StageConfig, TrainConfig):
    """params.yaml `train`: the trainer's hyper-parameters (meshpose.model.trainer.TrainConfig) and how the
    views' poses are set."""

    SECTION: ClassVar[str] = STAGE

    @field_validator("device")
    @classmethod
    def _known_device(cls, v: str) -> str:
        return check_device(v)

    @field_validator("encoder_weights")
    @classmethod
    def _weights_file_exists(cls, v: str | None) -> str | None:
        if v is not None and not Path(v).expanduser().is_file():
            raise ValueError(f"encoder_weights: no such file {v!r} (a torchvision-layout .pth state dict)")
        return v

    orbit_calibration: bool = Field(
        True, description="estimate each view set's input elevation, roll and scale from its silhouettes and use "
                          "the true Zero-1-to-3 orbit in an upright frame; false = the paper's P_y = I")


def run(params: dict[str, Any], ws: Workspace, shard: str | None = None) -> StageManifest:
    started = time.time()
    base, cfg = BaseConfig.from_params(params), Config.from_params(params)
    if cfg.input_photo and cfg.view_check != "none":
        raise ConfigError("train.input_photo and train.view_check cannot be combined yet (the check's verdicts "
                          "are per generated view); set one of them off")
    set_threads(base)
    out = ws.stage_dir(STAGE)
    by_id = view_sets(ws)
    sets = list(by_id.values())
    require_usable(STAGE, len(sets), "view sets")
    config = cfg.for_run(base.seed, base.device)
    calibrated = calibrate_view_sets(list(by_id), lambda oid: (by_id[oid].images(ws), by_id[oid].deltas_deg),
                                     make_camera(config)) if cfg.orbit_calibration else None
    write_rows(out / "calibration.parquet", list((calibrated or {}).values()), CalibrationRow)
    photos = input_photos(ws, list(by_id)) if cfg.input_photo else None
    images, mesh_ids, rotations, azimuths = stack_views(ws, sets, calibrated, photos=photos)
    result = train_with_progress(images, mesh_ids, rotations, config, "train neural meshes", num_meshes=len(sets),
                                 view_azimuths_deg=azimuths)
    save_encoder(out / "encoder.pt", result.encoder, result.model_settings(config, base.category, "instance"))
    clutter = result.clutter_bank.features if result.clutter_bank is not None else \
        torch.zeros(0, result.features.shape[-1])
    write_npz(out / "meshes.npz", {"vertices": np.asarray(result.vertices, np.float32),
                                   "faces": np.asarray(result.faces, np.int64),
                                   "features": result.features.detach().cpu().numpy().astype(np.float32),
                                   "clutter": clutter.detach().cpu().numpy().astype(np.float32)}, MESHES_NPZ)
    write_rows(out / "instances.parquet", [InstanceMeshRow(object_id=vs.object_id, mesh_index=i,
                                                           num_views=len(vs.rows)) for i, vs in enumerate(sets)],
               InstanceMeshRow)
    checks = view_check_rows(sets, result.view_scores, result.view_flags) if result.view_flags is not None else []
    write_rows(out / "view_checks.parquet", checks, ViewCheckRow)
    write_rows(out / "history.parquet", [EpochRow(epoch=int(h["epoch"]), loss=float(h["loss"]),
                                                  fg_loss=float(h["fg_loss"]), bg_loss=float(h["bg_loss"]))
                                         for h in result.history], EpochRow)
    stage_result = StageResult(inputs=[ws.stage_dir("superres") / "views.parquet"],
                               outputs=[out / "encoder.pt", out / "meshes.npz", out / "instances.parquet",
                                        out / "history.parquet", out / "calibration.parquet",
                                        out / "view_checks.parquet"])
    last = result.history[-1] if result.history else {}
    stage_result.counts = {"instances": len(sets), "views": int(len(images)), "epochs": config.epochs,
                           "final_loss_x1000": int(round(1000 * last.get("loss", float("nan")))) if last else 0,
                           "views_flagged": sum(c.flagged for c in checks)}
    manifest = finish_stage(ws, STAGE, {"base": base.model_dump(), STAGE: cfg.model_dump()}, stage_result, started,
                            {"meshes": 1, "instances": InstanceMeshRow.SCHEMA_VERSION})
    record_run_info(out, images_per_second_by_epoch=[round(float(h.get("images_per_s", 0.0)), 1)
                                                     for h in result.history])
    return manifest

"""Stage `train`: one neural mesh per instance and one shared contrastive encoder (DESIGN §1 step 4).

Reads only the super-resolved view sets and their *nominal* poses (P_m = LookAt(Δaz, Δel), P_y = I). It never
opens ``artifacts/prepare`` or any ``hidden/`` folder: a test runs it with those unreadable.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch
from pydantic import Field, field_validator

from meshpose.model.merge import compose_view_rotations
from meshpose.model.orbit_calibration import calibrate_orbit, orbit_rotations, rescale_views, view_silhouettes
from meshpose.model.trainer import TrainConfig, make_camera, train_neural_meshes
from meshpose.progress import progress_bar
from schemas.generate import VIEWS_NPZ, ViewRow
from schemas.manifest import StageManifest
from schemas.npz import read_npz, write_npz
from schemas.parquet import read_rows, write_rows
from schemas.train import MESHES_NPZ, CalibrationRow, EpochRow, InstanceMeshRow
from stages.base import (
    BaseConfig,
    StageConfig,
    StageResult,
    Workspace,
    check_device,
    finish_stage,
    record_run_info,
    require_usable,
)
from stages.checkpoints import save_encoder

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


def trainer_config(cfg: TrainConfig, base: BaseConfig, **overrides) -> TrainConfig:
    """The trainer settings of a run: the section, with the master seed and device of `base` folded in."""
    values = {name: getattr(cfg, name) for name in TrainConfig.model_fields}
    values["seed"] = base.seed * 7919 + cfg.seed
    if cfg.device == "auto":
        values["device"] = base.device
    return TrainConfig(**(values | overrides))


def set_threads(base: BaseConfig) -> None:
    if base.threads:
        torch.set_num_threads(base.threads)


def load_view_sets(ws: Workspace, stage: str = "superres") -> tuple[list[str], dict[str, list[ViewRow]]]:
    """Object ids (sorted) and their view rows (view order) from ``artifacts/<stage>/views.parquet``."""
    rows = read_rows(ws.stage_dir(stage) / "views.parquet", ViewRow)
    by_object: dict[str, list[ViewRow]] = {}
    for r in rows:
        by_object.setdefault(r.object_id, []).append(r)
    for views in by_object.values():
        views.sort(key=lambda r: r.view_index)
    return sorted(by_object), by_object


def stack_views(ws: Workspace, object_ids: list[str], by_object: dict[str, list[ViewRow]],
                calibration: dict[str, CalibrationRow] | None = None, frame_change=None):
    """All views of the given objects in their instance frames.

    Without ``calibration`` a view's rotation is the nominal LookAt(Δaz, Δel) (P_y = I). With it, the true orbit
    ``R(Δaz, e₀+Δel, θ₀)`` in the upright instance frame and the images zoomed by 1/scale. ``frame_change(i)``
    optionally maps instance frame i to another frame (merge: R_category_from_i; rotations become P·Rᵀ).
    Returns images (N, S, S, 3) uint8, mesh ids (N,) int64 (position in ``object_ids``), rotations (N, 3, 3) f32.
    """
    images, mesh_ids, rotations = [], [], []
    for i, oid in enumerate(object_ids):
        rows = by_object[oid]
        views = read_npz(ws.resolve(rows[0].path), VIEWS_NPZ)["images"][[r.view_index for r in rows]]
        if calibration is None:
            R = np.stack([np.reshape(r.nominal_rotation, (3, 3)) for r in rows])
        else:
            c = calibration[oid]
            R = orbit_rotations(_deltas(rows), c.elevation_deg, c.theta_deg).numpy()
            views = rescale_views(views, c.scale)
        if frame_change is not None:
            R = compose_view_rotations(R, frame_change(i))
        images.append(views)
        mesh_ids.append(np.full(len(rows), i, np.int64))
        rotations.append(R)
    return np.concatenate(images), np.concatenate(mesh_ids), np.concatenate(rotations).astype(np.float32)


def _deltas(rows: list[ViewRow]) -> np.ndarray:
    return np.array([[r.delta_azimuth_deg, r.delta_elevation_deg] for r in rows])


def calibrate_view_sets(ws: Workspace, object_ids, by_object, config: TrainConfig) -> dict[str, CalibrationRow]:
    """Silhouette-based (e₀, θ₀, scale) of every view set (meshpose.model.orbit_calibration); views only."""
    camera = make_camera(config)
    out = {}
    with progress_bar("calibrate input cameras", total=len(object_ids)) as advance:
        for oid in object_ids:
            rows = by_object[oid]
            views = read_npz(ws.resolve(rows[0].path), VIEWS_NPZ)["images"][[r.view_index for r in rows]]
            c = calibrate_orbit(view_silhouettes(views), _deltas(rows), camera.image_size, camera.focal_px,
                                camera.distance)
            out[oid] = CalibrationRow(object_id=oid, elevation_deg=c.elevation_deg, theta_deg=c.theta_deg,
                                      scale=c.scale, score=c.score, nominal_score=c.nominal_score)
            advance()
    return out


def load_calibration(ws: Workspace) -> dict[str, CalibrationRow] | None:
    path = ws.stage_dir(STAGE) / "calibration.parquet"
    rows = read_rows(path, CalibrationRow) if path.exists() else []
    return {r.object_id: r for r in rows} or None


def encoder_settings(result, config: TrainConfig) -> dict[str, Any]:
    cam = result.camera
    return {"encoder": config.encoder, "d": int(result.encoder.out_dim), "stride": int(cam.feature_stride),
            "image_size": int(cam.image_size), "focal_px": float(cam.focal_px), "distance": float(cam.distance),
            "icosphere_radius": config.icosphere_radius, "icosphere_subdivisions": config.icosphere_subdivisions}


def train_with_progress(images, mesh_ids, rotations, config: TrainConfig, description: str, **kwargs):
    steps_per_epoch = -(-len(images) // config.batch_size)
    with progress_bar(description, total=max(1, steps_per_epoch * config.epochs)) as advance:
        return train_neural_meshes(images, mesh_ids, rotations, config,
                                   progress=lambda epoch, step, total: advance(), **kwargs)


def run(params: dict[str, Any], ws: Workspace, shard: str | None = None) -> StageManifest:
    started = time.time()
    base, cfg = BaseConfig.from_params(params), Config.from_params(params)
    set_threads(base)
    out = ws.stage_dir(STAGE)
    object_ids, by_object = load_view_sets(ws)
    require_usable(STAGE, len(object_ids), "view sets")
    config = trainer_config(cfg, base)
    calibration = calibrate_view_sets(ws, object_ids, by_object, config) if cfg.orbit_calibration else None
    write_rows(out / "calibration.parquet", list((calibration or {}).values()), CalibrationRow)
    images, mesh_ids, rotations = stack_views(ws, object_ids, by_object, calibration)
    result = train_with_progress(images, mesh_ids, rotations, config, "train neural meshes",
                                 num_meshes=len(object_ids))
    write_outputs(out, result, config, [(oid, len(by_object[oid])) for oid in object_ids])
    stage_result = StageResult(inputs=[ws.stage_dir("superres") / "views.parquet"],
                               outputs=[out / "encoder.pt", out / "meshes.npz", out / "instances.parquet",
                                        out / "history.parquet", out / "calibration.parquet"])
    last = result.history[-1] if result.history else {}
    speed = [round(float(h.get("images_per_s", 0.0)), 1) for h in result.history]
    stage_result.counts = {"instances": len(object_ids), "views": int(len(images)), "epochs": config.epochs,
                           "final_loss_x1000": int(round(1000 * last.get("loss", float("nan"))))
                           if last else 0}
    manifest = finish_stage(ws, STAGE, {"base": base.model_dump(), STAGE: cfg.model_dump()}, stage_result, started,
                            {"meshes": 1, "instances": InstanceMeshRow.SCHEMA_VERSION})
    record_run_info(out, images_per_second_by_epoch=speed)
    return manifest


def write_outputs(out: Path, result, config: TrainConfig, objects: list[tuple[str, int]]) -> None:
    save_encoder(out / "encoder.pt", result.encoder, encoder_settings(result, config))
    clutter = result.clutter_bank.features if result.clutter_bank is not None else torch.zeros(0, result.features
                                                                                                .shape[-1])
    write_npz(out / "meshes.npz", {"vertices": np.asarray(result.vertices, np.float32),
                                   "faces": np.asarray(result.faces, np.int64),
                                   "features": result.features.detach().cpu().numpy().astype(np.float32),
                                   "clutter": clutter.detach().cpu().numpy().astype(np.float32)}, MESHES_NPZ)
    write_rows(out / "instances.parquet", [InstanceMeshRow(object_id=oid, mesh_index=i, num_views=n)
                                           for i, (oid, n) in enumerate(objects)], InstanceMeshRow)
    write_rows(out / "history.parquet", [EpochRow(epoch=int(h["epoch"]), loss=float(h["loss"]),
                                                  fg_loss=float(h["fg_loss"]), bg_loss=float(h["bg_loss"]))
                                         for h in result.history], EpochRow)

"""Stage `upper_bound`: the same training code on exact views with their true poses, the bound every
zero-annotation result is reported beside.

Synthetic sources only (it reads the hidden shapes and poses): the emulator with no noise re-renders every
training instance segment kept on generate's view grid and at generate's view size, the views go through
superres's own configured upscaler (read from superres's manifest), and one neural mesh is trained in the object
frame with the true rotations. Writes a category-model folder like merge's (``schemas.model``, frame 'object',
its hulls carved from the exact views at their true poses, its foreground head fitted on them as merge fits
its own), which evaluate scores. On a real-data source there
is no hidden shape: the stage writes no model and says so.
"""

from __future__ import annotations

import time
from typing import Any, ClassVar

import numpy as np
from pydantic import Field

from meshpose.backends.superres import UpscalerSettings, upscaler_from_settings
from meshpose.geometry.pose import pascal_pose_to_rotmat
from meshpose.inference.model import save_category_model
from meshpose.model.foreground_head import fit_foreground_head
from meshpose.model.orbit_calibration import view_silhouettes
from meshpose.model.trainer import TrainConfig, train_with_progress
from meshpose.model.visual_hull import hulls_by_group
from schemas.manifest import StageManifest
from schemas.model import ENCODER_FILE, MESH_FILE, write_optional_files
from stages.base import (
    BaseConfig,
    StageConfig,
    StageResult,
    Workspace,
    finish_stage,
    require_usable,
    section_as,
    set_threads,
)
from stages.catalog.configs import stage_config
from stages.catalog.images import input_photos, resized_photo, training_segments
from stages.catalog.truth import HiddenTruth, has_hidden_shapes
from stages.catalog.views import view_sets

STAGE = "upper_bound"


class Config(StageConfig):
    SECTION: ClassVar[str] = STAGE
    enabled: bool = Field(True, description="train the upper bound (synthetic sources; real data has no hidden "
                                            "shapes and gets none)")


def exact_views(ws: Workspace, category: str, input_photo: bool = False
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Exact emulated views of every training instance segment kept, on generate's grid and at its view size,
    upscaled like superres did; with ``input_photo`` each instance's segmented photo too, at its true pose (as
    train.input_photo gives the zero-annotation model). Returns images (N, S, S, 3) uint8, rotations (N, 3, 3)
    float32, object frame → camera, (N,) int64 the instance each image is a view of (−1 for the photos), the
    training photos' true rotations (M, 3, 3) float64 (the elevation prior's, as merge gives zero-annotation its
    photos' found ones), and each image's azimuth change from its input camera (N,) float64 degrees (0 for the
    photos; ``train.far_view_weight`` weighs them as train weighs the generated views)."""
    from meshpose.synth import EmulatorNoise, emulate_views

    sets = view_sets(ws, "generate")
    size = int(stage_config(ws, "generate")["generate"]["image_size"])
    upscale = upscaler_from_settings(section_as(stage_config(ws, "superres"), "superres", UpscalerSettings))
    truth = HiddenTruth(ws)
    rows = training_segments(ws)
    photos = input_photos(ws, [row.image_id for row in rows]) if input_photo else {}
    images, rotations, instance, photo_rotations, azimuths = [], [], [], [], []
    for index, row in enumerate(rows):
        vs = sets[row.image_id]
        inst = truth.instance(row, size, category)
        views = emulate_views(inst.shape, inst.pose, vs.deltas_deg, size, inst.focal_px, inst.distance,
                              EmulatorNoise.exact(), np.random.default_rng(0))
        images.append(upscale(views.images))
        rotations.append(pascal_pose_to_rotmat(*views.true_poses.T))
        instance.append(np.full(len(views.images), index, np.int64))
        azimuths.append(vs.delta_azimuths_deg)
        photo_rotations.append(pascal_pose_to_rotmat(*np.asarray(inst.pose, np.float64)[:, None]))
        if input_photo:
            images.append(resized_photo(photos[row.image_id], images[-1].shape[1])[None])
            rotations.append(photo_rotations[-1])
            instance.append(np.full(1, -1, np.int64))
            azimuths.append(np.zeros(1))
    return (np.concatenate(images), np.concatenate(rotations).astype(np.float32), np.concatenate(instance),
            np.concatenate(photo_rotations).astype(np.float64), np.concatenate(azimuths))


def run(params: dict[str, Any], ws: Workspace, shard: str | None = None) -> StageManifest:
    started = time.time()
    base, cfg = BaseConfig.from_params(params), Config.from_params(params)
    train_cfg = section_as(params, "train", TrainConfig)
    set_threads(base)
    out = ws.stage_dir(STAGE)
    out.mkdir(parents=True, exist_ok=True)
    config = {"base": base.model_dump(), STAGE: cfg.model_dump(), "train": params.get("train", {})}
    result = StageResult()
    # a disabled or real-data run leaves no old model behind (write_optional_files removes the optional files)
    for stale in (out / ENCODER_FILE, out / MESH_FILE):
        stale.unlink(missing_ok=True)
    write_optional_files(out, None, None)
    if not cfg.enabled or not has_hidden_shapes(ws):
        result.counts = {"trained": 0}
        return finish_stage(ws, STAGE, config, result, started)
    images, rotations, instance, photos, azimuths = exact_views(ws, base.category, train_cfg.input_photo)
    require_usable(STAGE, len(images), "exact views")
    train_config = train_cfg.for_run(base.seed, base.device)
    trained = train_with_progress(images, np.zeros(len(images), np.int64), rotations, train_config,
                                  "train upper bound", num_meshes=1, view_azimuths_deg=azimuths)
    settings = trained.model_settings(train_config, base.category, "object")
    clutter = trained.clutter_bank.features.detach().cpu().numpy() if trained.clutter_bank is not None else None
    head = fit_foreground_head(trained.encoder, images, steps=train_cfg.foreground_head_steps, seed=base.seed) \
        if train_cfg.foreground_head_steps else None
    result.outputs = save_category_model(out, trained.encoder, settings, trained.vertices, trained.faces,
                                         trained.features[0].detach().cpu().numpy(), clutter,
                                         hulls_by_group(view_silhouettes(images), rotations, instance,
                                                        settings.image_size, settings.focal_px, settings.distance),
                                         photos, head)
    result.counts = {"trained": 1, "views": int(len(images)), "epochs": train_config.epochs}
    return finish_stage(ws, STAGE, config, result, started)

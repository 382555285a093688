"""Stage `generate`: the novel-view set of each training object (the paper's Zero-1-to-3 step).

Backends: `zero123_onnx` (a user's exported Zero-1-to-3 folder, run by onnxruntime) or `emulator` (synthetic
world only: re-renders the hidden instance on Zero-1-to-3's *true* orbit with honest pose noise). Either way the
table carries only the nominal poses P_m = LookAt(Δaz, Δel) the paper trains with; the emulator's true poses go
to ``hidden/`` for measuring the noise.
"""

from __future__ import annotations

import time
from typing import Any, ClassVar, Literal

import numpy as np
from pydantic import Field

from meshpose.geometry.views import nominal_view_rotmat, paper_view_grid_deg
from schemas.generate import VIEWS_NPZ, TrueViewPoseRow, ViewRow
from schemas.manifest import StageManifest, config_hash
from schemas.npz import read_npz, write_npz
from schemas.parquet import write_rows
from schemas.segment import CROP_NPZ, SegmentRow
from stages.base import (
    BaseConfig,
    ConfigError,
    StageConfig,
    StageResult,
    Workspace,
    finish_shard,
    finish_stage,
    inputs_fingerprint,
    map_objects,
    parse_shard,
    require_usable,
)
from stages.catalog.images import training_segments
from stages.catalog.truth import HiddenTruth

STAGE = "generate"


class Config(StageConfig):
    SECTION: ClassVar[str] = STAGE
    backend: Literal["emulator", "zero123_onnx"] = Field("emulator", description="view generator")
    num_views: int = Field(84, ge=1, le=84, description="views per object from the paper's 12×7 grid")
    view_grid: Literal["paper", "orbit"] = Field(
        "paper", description="Δaz of the 12×7 grid: 'paper' = 0, ±15, ±30, ±45, ±60, ±90, 180 (11 of 12 within "
                             "±90° of the input); 'orbit' = every 30° around the whole orbit (more views of the "
                             "far side, where Zero-1-to-3 flips and hallucinates)")
    view_subset: Literal["spread", "balanced"] = Field(
        "spread", description="which views of the grid num_views < 84 keeps: 'spread' = evenly spaced indices of "
                              "the elevation-major grid (at 42: Δaz ≤ 0 only at Δel 0, ±15; Δaz > 0 mostly at "
                              "±30, ±45); 'balanced' = as many views per elevation, evenly spaced azimuths, every "
                              "other elevation shifted half a step (at 42: every side at every elevation band)")
    image_size: int = Field(128, ge=16, description="generated view side, pixels (Zero-1-to-3: 256)")
    model_dir: str | None = Field(None, description="zero123_onnx: the exported model folder")
    steps: int = Field(50, ge=1, description="zero123_onnx: DDIM steps")
    guidance_scale: float = Field(3.0, ge=0, description="zero123_onnx: classifier-free guidance scale")
    sigma_azimuth_deg: float = Field(10.0, ge=0, description="emulator: azimuth noise std (estimate)")
    sigma_elevation_deg: float = Field(5.0, ge=0, description="emulator: elevation noise std (estimate)")
    janus_p: float = Field(0.15, ge=0, le=1, description="emulator: front/back flip probability for |Δaz| ≥ 90° "
                                                        "(estimate; users report frequent 180° flips on cars)")
    orbit_tilt_sigma_deg: float = Field(
        10.0, ge=0, description="emulator: std of the per-instance error of the input elevation Zero-1-to-3 "
                                "guesses; its views orbit a wrongly tilted axis (estimate; One-2-3-45 added an "
                                "elevation estimator for it)")
    scale_drift: float = Field(0.05, ge=0, description="emulator: std of the per-view log zoom (estimate)")
    centre_drift: float = Field(0.02, ge=0, description="emulator: std of the per-view shift, fraction of the "
                                                        "view side (estimate)")
    hallucination_p: float = Field(
        0.3, ge=0, le=1, description="emulator: probability that a view of the unseen side (|Δaz| ≥ "
                                     "hallucination_min_abs_daz_deg) shows another instance or the mirrored front "
                                     "(estimate)")
    hallucination_min_abs_daz_deg: float = Field(120.0, ge=0, le=180, description="emulator: see hallucination_p")
    blur_sigma_px: float = Field(0.6, ge=0, description="emulator: blur std, pixels")
    color_shift: float = Field(0.05, ge=0, description="emulator: per-view colour gain std")
    texture_noise: float = Field(0.03, ge=0, description="emulator: additive texture noise amplitude")
    drift_growth: float = Field(1.0, ge=0, description="emulator: colour, texture and blur grow by 1 + this · "
                                                       "|Δaz|/180° (estimate)")
    detail_loss: float = Field(0.5, ge=0, description="emulator: far views are down- and up-sampled by 1 + this "
                                                      "· |Δaz|/180° (estimate)")


def run(params: dict[str, Any], ws: Workspace, shard: str | None = None) -> StageManifest:
    started = time.time()
    base, cfg = BaseConfig.from_params(params), Config.from_params(params)
    out = ws.stage_dir(STAGE)
    segments_table = ws.stage_dir("segment") / "segments.parquet"
    objects = training_segments(ws)
    require_usable(STAGE, len(objects), "segmented training objects")
    deltas = paper_view_grid_deg(cfg.num_views, cfg.view_grid, cfg.view_subset)
    if cfg.backend == "zero123_onnx" and not cfg.model_dir:
        raise ConfigError("generate.backend = 'zero123_onnx' needs generate.model_dir (an exported model folder; "
                          "see `pipeline export zero123`)")
    cfg_dict = {"base": base.model_dump(), STAGE: cfg.model_dump()}
    npz_path = lambda r: out / "views" / f"{r.image_id}.npz"  # noqa: E731

    def make_compute():  # built once per process (a Ray actor too): the ONNX sessions or the emulator
        generate_one = (_emulator if cfg.backend == "emulator" else _zero123)(cfg, base, ws, deltas)

        def compute(row: SegmentRow, path) -> dict:
            images, truth = generate_one(row)
            write_npz(path, {"images": images}, VIEWS_NPZ)
            return {"num_views": len(images), "truth": truth}

        return compute

    summaries, others = map_objects(ws, STAGE, objects, key=lambda r: r.image_id, output=npz_path,
                                    make_compute=make_compute, cfg_hash=config_hash(cfg_dict),
                                    shard=parse_shard(shard), description="generate views",
                                    inputs=lambda r: _inputs(ws, cfg, r), params=params,
                                    needs_gpu=cfg.backend == "zero123_onnx")
    result = StageResult(inputs=[segments_table])
    if others:
        return finish_shard(ws, STAGE, cfg_dict, result, started, len(summaries), len(others))
    views, truths = [], []
    for row in objects:
        for m, (daz, delv) in enumerate(deltas):
            views.append(ViewRow(object_id=row.image_id, view_index=m, delta_azimuth_deg=float(daz),
                                 delta_elevation_deg=float(delv), nominal_azimuth_deg=float(daz),
                                 nominal_elevation_deg=float(delv), nominal_theta_deg=0.0,
                                 nominal_rotation=nominal_view_rotmat(np.radians(daz), np.radians(delv)).ravel()
                                 .tolist(), path=ws.relative(npz_path(row))))
        for m, t in enumerate(summaries[row.image_id].get("truth") or []):
            truths.append(TrueViewPoseRow(object_id=row.image_id, view_index=m, **t))
    write_rows(out / "views.parquet", views, ViewRow)
    result.outputs.append(out / "views.parquet")
    if truths:
        write_rows(ws.hidden_dir(STAGE) / "true_view_poses.parquet", truths, TrueViewPoseRow)
    result.counts = {"objects": len(objects), "views": len(views)}
    return finish_stage(ws, STAGE, cfg_dict, result, started, {"views": ViewRow.SCHEMA_VERSION})


def _inputs(ws: Workspace, cfg: Config, row: SegmentRow) -> str:
    """What one view set is made from: its crop and row, and for the emulator the hidden truth it re-renders."""
    parts = [ws.resolve(row.crop_path), row]
    if cfg.backend == "emulator":
        hidden = ws.hidden_dir("prepare")
        parts += [hidden / "gt_poses.parquet", hidden / "instances.parquet"]
    return inputs_fingerprint(*parts)


def _emulator(cfg: Config, base: BaseConfig, ws: Workspace, deltas: np.ndarray):
    """The emulator reads the hidden shape and true pose of each object (it plays the diffusion model, which
    'knows' the object from the image): nothing of it reaches the views table."""
    from meshpose.synth import EmulatorNoise, emulate_views
    from meshpose.synth.world import WorldSettings, prior_shape

    truth = HiddenTruth(ws)
    noise = EmulatorNoise(**{name: getattr(cfg, name) for name in EmulatorNoise.__dataclass_fields__
                             if name in Config.model_fields})
    # the prior hallucinations draw from: painted procedural instances outside every split (Zero-1-to-3 draws an
    # unseen side from what it learned of the category)
    world = WorldSettings()

    def generate(row: SegmentRow):
        inst = truth.instance(row, cfg.image_size, base.category)
        key = _stable_int(row.image_id)
        rng = np.random.default_rng([base.seed, key])
        prior = prior_shape(base.category, key % 10_000, world) if noise.hallucination_p > 0 else None
        views = emulate_views(inst.shape, inst.pose, deltas, cfg.image_size, inst.focal_px, inst.distance, noise, rng,
                              prior=prior)
        truth_rows = [{"azimuth_deg": float(np.degrees(p[0])), "elevation_deg": float(np.degrees(p[1])),
                       "theta_deg": float(np.degrees(p[2])), "janus": bool(j), "hallucinated": bool(h),
                       "orbit_tilt_deg": float(views.orbit_tilt_deg), "rotation": R.ravel().tolist()}
                      for p, j, h, R in zip(views.true_poses, views.janus, views.hallucinated, views.true_rotations,
                                            strict=True)]
        return views.images, truth_rows

    return generate


def _zero123(cfg: Config, base: BaseConfig, ws: Workspace, deltas: np.ndarray):
    import cv2

    from meshpose.backends.zero123 import Zero123OnnxGenerator

    generator = Zero123OnnxGenerator(cfg.model_dir, steps=cfg.steps, guidance_scale=cfg.guidance_scale)

    def generate(row: SegmentRow):
        crop = read_npz(ws.resolve(row.crop_path), CROP_NPZ)["image"]
        if crop.shape[0] != 256:
            crop = cv2.resize(crop, (256, 256), interpolation=cv2.INTER_AREA)
        images = generator.generate(crop, deltas, seed=base.seed * 1_000_003 + _stable_int(row.image_id))
        if cfg.image_size != images.shape[1]:
            images = np.stack([cv2.resize(im, (cfg.image_size, cfg.image_size), interpolation=cv2.INTER_AREA)
                               for im in images])
        return images, None

    return generate


def _stable_int(text: str) -> int:
    import zlib

    return zlib.crc32(text.encode())

"""Stage `superres`: upsample every view set (the paper: 256 → 512 with Real-ESRGAN)."""

from __future__ import annotations

import time
from typing import Any, ClassVar

from meshpose.backends.superres import UpscalerSettings
from schemas.generate import VIEWS_NPZ, ViewRow
from schemas.manifest import StageManifest, config_hash
from schemas.npz import read_npz, write_npz
from schemas.parquet import read_rows, write_rows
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

STAGE = "superres"


class Config(StageConfig, UpscalerSettings):
    """params.yaml `superres`: the upscaler (meshpose.backends.superres.UpscalerSettings)."""

    SECTION: ClassVar[str] = STAGE


def run(params: dict[str, Any], ws: Workspace, shard: str | None = None) -> StageManifest:
    from meshpose.backends.superres import upscaler_from_settings

    started = time.time()
    base, cfg = BaseConfig.from_params(params), Config.from_params(params)
    out = ws.stage_dir(STAGE)
    views_table = ws.stage_dir("generate") / "views.parquet"
    views = read_rows(views_table, ViewRow)
    objects = sorted({v.object_id: v.path for v in views}.items())
    require_usable(STAGE, len(objects), "view sets")
    cfg_dict = {"base": base.model_dump(), STAGE: cfg.model_dump()}
    npz_path = lambda item: out / "views" / f"{item[0]}.npz"  # noqa: E731

    def make_compute():  # built once per process (a Ray actor too): the ONNX session
        try:
            upscale = upscaler_from_settings(cfg)
        except ValueError as exc:
            raise ConfigError(str(exc)) from None

        def compute(item, path) -> dict:
            images = read_npz(ws.resolve(item[1]), VIEWS_NPZ)["images"]
            upscaled = upscale(images)
            write_npz(path, {"images": upscaled}, VIEWS_NPZ)
            return {"size": int(upscaled.shape[1])}

        return compute

    summaries, others = map_objects(ws, STAGE, objects, key=lambda it: it[0], output=npz_path,
                                    make_compute=make_compute, cfg_hash=config_hash(cfg_dict),
                                    shard=parse_shard(shard), description="superres",
                                    inputs=lambda it: inputs_fingerprint(ws.resolve(it[1])),
                                    params=params, needs_gpu=cfg.backend != "lanczos")
    result = StageResult(inputs=[views_table])
    if others:
        return finish_shard(ws, STAGE, cfg_dict, result, started, len(summaries), len(others))
    rows = [v.model_copy(update={"path": ws.relative(npz_path((v.object_id, v.path)))}) for v in views]
    write_rows(out / "views.parquet", rows, ViewRow)
    result.outputs.append(out / "views.parquet")
    result.counts = {"objects": len(objects), "views": len(rows),
                     "size": next(iter(summaries.values()))["size"]}
    return finish_stage(ws, STAGE, cfg_dict, result, started, {"views": ViewRow.SCHEMA_VERSION})

"""Stage `segment`: delineate each object and crop it centred on white (the paper's first step).

Training and test images alike: one NPZ per image (crop + mask), resumable per image; a bad file or an empty /
border-filling mask is recorded as rejected with its reason and the run goes on. Each row records the crop's
camera — the mask's box in the original image's pixels and the similarity original → crop (scale, offset) — so
evaluate's ``crop=segment`` protocol sees test photos exactly as ``pipeline predict`` sees a user's photo.
"""

from __future__ import annotations

import time
from typing import Any, ClassVar, Literal

import numpy as np
from pydantic import Field, model_validator

from meshpose.imageio import ImageReadError, read_image_rgb
from schemas.manifest import Rejected, StageManifest, config_hash
from schemas.npz import write_npz
from schemas.parquet import read_rows, write_rows
from schemas.prepare import ImageRow
from schemas.segment import CROP_NPZ, SegmentRow
from stages.base import (
    BaseConfig,
    ItemRejected,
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

STAGE = "segment"


class Config(StageConfig):
    SECTION: ClassVar[str] = STAGE
    backend: Literal["threshold", "grabcut", "sam_onnx"] = Field(
        "threshold", description="threshold (white backgrounds), grabcut (OpenCV, from a box) or sam_onnx")
    test_backend: Literal["threshold", "grabcut", "sam_onnx", "box"] | None = Field(
        None, description="test images: None = the training backend (what a user's photo gets); 'box' = the "
                          "box the data set gives (an annotation); or another segmentation backend")
    encoder_path: str | None = Field(None, description="sam_onnx: image encoder .onnx")
    decoder_path: str | None = Field(None, description="sam_onnx: mask decoder .onnx")
    crop_size: int = Field(256, ge=32, description="crop side, pixels")
    fit: int = Field(200, ge=8, description="the mask box's long side in the crop, pixels")
    min_area_fraction: float = Field(0.002, ge=0, lt=1, description="smaller masks are rejected")
    remove_shadow: bool = Field(True, description="threshold: leave the ground shadow on a plain backdrop out of "
                                                  "the mask (brightness/chromaticity test bounded by edges); "
                                                  "false = every non-white pixel is object")

    @model_validator(mode="after")
    def _consistent(self):
        if self.fit > self.crop_size:
            raise ValueError(f"fit = {self.fit} must be ≤ crop_size = {self.crop_size}")
        if "sam_onnx" in (self.backend, self.test_backend) and not (self.encoder_path and self.decoder_path):
            raise ValueError("backend 'sam_onnx' needs encoder_path and decoder_path (SAM / MobileSAM ONNX exports)")
        return self


def run(params: dict[str, Any], ws: Workspace, shard: str | None = None) -> StageManifest:
    from meshpose.backends.crop import crop_on_white
    from meshpose.backends.segment import build_segmenter

    started = time.time()
    base, cfg = BaseConfig.from_params(params), Config.from_params(params)
    out = ws.stage_dir(STAGE)
    images_table = ws.stage_dir("prepare") / "images.parquet"
    images = read_rows(images_table, ImageRow)
    test_backend = cfg.test_backend or cfg.backend
    cfg_dict = {"base": base.model_dump(), STAGE: cfg.model_dump()}

    def make_compute():  # built once per process (a Ray actor too): the ONNX sessions
        segmenters = {"train": build_segmenter(cfg.backend, **_options(cfg, cfg.backend))}
        if test_backend != "box":
            segmenters["test"] = build_segmenter(test_backend, **_options(cfg, test_backend))

        def compute(row: ImageRow, path) -> dict:
            try:
                loaded = read_image_rgb(ws.resolve(row.path))
            except ImageReadError as exc:
                raise ItemRejected(exc.reason) from None
            box = [c * loaded.downscale for c in row.box] if row.box else None
            if row.split == "test" and test_backend == "box":
                if box is None:
                    raise ItemRejected("test image without a box (test_backend 'box' needs one)")
                mask = _box_mask(loaded.image.shape[:2], box)
                quality = {"area_fraction": float(mask.mean()), "border_contact": 0.0}
            else:  # a test photo is segmented as a user's would be: without the data set's box
                segmenter = segmenters.get(row.split, segmenters["train"])
                result = segmenter(loaded.image, None if row.split == "test" else box)
                if result.reject_reason:
                    raise ItemRejected(result.reject_reason)
                mask, quality = result.mask, result.quality
            crop, transform = crop_on_white(loaded.image, mask, out_size=cfg.crop_size, fit=cfg.fit)
            crop_mask = _crop_mask(mask, transform, cfg.crop_size)
            write_npz(path, {"image": crop, "mask": crop_mask}, CROP_NPZ)
            ys, xs = mask.nonzero()
            box_read = np.array([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], np.float64)
            return {"box": (box_read / loaded.downscale).tolist(),  # the file's pixels, like the row's box
                    "scale": float(transform.scale) * loaded.downscale, "offset_u": float(transform.offset_u),
                    "offset_v": float(transform.offset_v), **{k: float(v) for k, v in quality.items()}}

        return compute

    uses_onnx = "sam_onnx" in (cfg.backend, test_backend)
    summaries, others = map_objects(ws, STAGE, images, key=lambda r: r.image_id,
                                    output=lambda r: out / "crops" / f"{r.image_id}.npz", make_compute=make_compute,
                                    cfg_hash=config_hash(cfg_dict), shard=parse_shard(shard),
                                    description="segment",
                                    inputs=lambda r: inputs_fingerprint(ws.resolve(r.path), r),
                                    params=params, needs_gpu=uses_onnx)
    result = StageResult(inputs=[images_table])
    if others:
        return finish_shard(ws, STAGE, cfg_dict, result, started, len(summaries), len(others))
    rows = []
    for row in images:
        s = summaries[row.image_id]
        if "rejected" in s:
            rows.append(SegmentRow(image_id=row.image_id, split=row.split, status="rejected", reason=s["rejected"]))
            result.rejected.append(Rejected(item_id=row.image_id, reason=s["rejected"], path=row.path))
            continue
        rows.append(SegmentRow(image_id=row.image_id, split=row.split, status="ok",
                               crop_path=ws.relative(out / "crops" / f"{row.image_id}.npz"), box=s["box"],
                               crop_scale=s["scale"], crop_offset_u=s["offset_u"], crop_offset_v=s["offset_v"],
                               area_fraction=s.get("area_fraction"), border_contact=s.get("border_contact")))
    ok_train = sum(r.status == "ok" and r.split == "train" for r in rows)
    require_usable(STAGE, ok_train, "training images", result.rejected)
    write_rows(out / "segments.parquet", rows, SegmentRow)
    result.outputs.append(out / "segments.parquet")
    result.counts = {"images": len(rows), "ok": sum(r.status == "ok" for r in rows),
                     "rejected": len(result.rejected), "train_ok": ok_train}
    return finish_stage(ws, STAGE, cfg_dict, result, started, {"segments": SegmentRow.SCHEMA_VERSION})


def _options(cfg: Config, backend: str) -> dict:
    options = {"min_area": cfg.min_area_fraction}
    if backend == "threshold" and not cfg.remove_shadow:
        options["shadow"] = None
    if backend == "sam_onnx":  # Config guarantees both paths are set
        options |= {"encoder_path": cfg.encoder_path, "decoder_path": cfg.decoder_path}
    return options


def _box_mask(shape, box):
    mask = np.zeros(shape, bool)
    x0, y0, x1, y1 = (int(round(v)) for v in box)
    mask[max(y0, 0):max(y1, 0), max(x0, 0):max(x1, 0)] = True
    return mask


def _crop_mask(mask, transform, size):
    import cv2

    warped = cv2.warpAffine(mask.astype(np.uint8) * 255, transform.cv2_matrix(), (size, size),
                            flags=cv2.INTER_LINEAR, borderValue=0)
    return warped > 127

"""Stage `evaluate`: render-and-compare pose estimation on the held-out test images, with the upper bound.

It trains nothing: it scores the model folders its protocols name — ``zero_annotation`` ← merge's category model
(one annotated test image, drawn by the seed and left out of the scores, aligns the learned frame with the object
frame), ``upper_bound`` ← upper_bound's (exact views, true poses; object frame, no alignment). Test photos are
cropped as ``crop`` says: ``known`` (default; the paper's and NeMo's protocol: the object's centre and scale from
the annotation) or ``segment`` (segment's box of each test photo and the predictor's fit search: what
``pipeline predict`` does with a user's photo; a photo segment rejected counts as a miss, 180°). Every pose
search goes through ``meshpose.inference.predictor.PoseEstimator``.
"""

from __future__ import annotations

import time
from typing import Any, ClassVar, Literal

import numpy as np
from pydantic import Field

from meshpose.inference.model import is_model_folder, load_category_model
from meshpose.inference.predictor import PoseEstimator, SearchSettings
from meshpose.metrics import (
    DEFAULT_ALIGNMENT_KIND,
    AlignmentKind,
    acc30_over_aligners,
    alignment_from_one,
    oracle_alignment,
    rotation_errors_deg,
    score_protocol,
    stack_hypotheses,
)
from schemas.evaluate import Metrics, PredictionRow, ProtocolMetrics
from schemas.io import atomic_write_text
from schemas.manifest import StageManifest
from schemas.parquet import write_rows
from stages.base import (
    BaseConfig,
    StageConfig,
    StageResult,
    Workspace,
    finish_stage,
    record_run_info,
    require_usable,
    set_threads,
)
from stages.catalog.models import model_folder
from stages.catalog.test_split import TestSet, test_set
from stages.evaluate_report import write_pictures

STAGE = "evaluate"
Protocol = Literal["zero_annotation", "upper_bound"]
MODEL_OF = {"zero_annotation": "merge", "upper_bound": "upper_bound"}  # protocol → the stage whose model it scores


class Config(StageConfig, SearchSettings):
    """params.yaml `evaluate`: the pose search (meshpose.inference.predictor.SearchSettings) and the protocol."""

    SECTION: ClassVar[str] = STAGE
    protocols: list[Protocol] = Field(["zero_annotation", "upper_bound"], description="what to measure")
    crop: Literal["known", "segment"] = Field(
        "known", description="test crops: 'known' = the annotation's object centre and scale (the paper's "
                             "protocol); 'segment' = segment's box and the fit search (what `pipeline predict` does)")
    alignment: AlignmentKind = Field(
        DEFAULT_ALIGNMENT_KIND,
        description="what the one annotated image fixes of the learned frame: 'rotation' = the whole rotation "
                    "A = R_predᵀ·R_true (the paper; the aligner's elevation and roll errors pass to every image), "
                    "'yaw' = only its turn about up (the learned frame is upright: orbit calibration, "
                    "merge.level_frame); "
                    "also the upper bound's aligned diagnostics")
    max_images: int | None = Field(None, ge=1, description="evaluate only the first N test images")
    overlays: int = Field(6, ge=0, description="pose-overlay PNGs written for the first N test images")


def estimate_test_set(estimator: PoseEstimator, tests: TestSet, crop: str):
    """Top-k hypotheses per test image (model frame, best first) and the (N, S, S, 3) crops they came from;
    segment's masks feed the search's silhouette term."""
    if crop == "known":
        crops = tests.known_crops(estimator.camera)
        return estimator.estimate_crops(crops, masks=tests.known_masks(estimator.camera)), crops
    from meshpose.backends.crop import CropTransform, warp_to_canvas

    S = estimator.camera.image_size
    hyps, crops = [], []
    for t in tests.images:
        if not t.segmented:
            hyps.append([])
            crops.append(np.full((S, S, 3), 255, np.uint8))
            continue
        image = t.load()
        pred = estimator.estimate(image, box=tuple(t.segment.box), top_k=estimator.search.top_k,
                                  object_mask=t.segment_mask(CropTransform(1.0, 0.0, 0.0), image.shape[:2]))
        hyps.append(pred.hypotheses)
        crops.append(warp_to_canvas(image, pred.crop.transform, S))
    return hyps, np.stack(crops)


def seed_aligner(n: int, seed: int) -> int:
    """The test image whose annotation aligns the learned frame (the paper's protocol: one, drawn by the seed)."""
    return int(np.random.default_rng([seed, 11]).integers(n))


def _aligned(R: np.ndarray, R_gt: np.ndarray, aligner: int, kind: AlignmentKind) -> np.ndarray:
    """(N, k, 3, 3) hypotheses aligned by image ``aligner``'s top-1 (unchanged when it has none)."""
    if not np.isfinite(R[aligner, 0]).all():
        return R
    return R @ alignment_from_one(R[aligner, 0], R_gt[aligner], kind)


def alignment_diagnostics(tests: TestSet, hyps, aligner: int, kind: AlignmentKind) -> dict:
    """Acc30 over every choice of aligner and under the seed's aligner (one-image alignments of ``kind``), and
    with the least-squares rotation (a diagnostic of the frame's consistency, whatever the kind)."""
    R_top1, R_gt = stack_hypotheses(hyps)[:, 0], tests.rotations
    n = len(R_gt)
    keep = np.arange(n) != aligner
    seed_err = rotation_errors_deg(_aligned(R_top1[:, None], R_gt, aligner, kind)[:, 0], R_gt)[keep]
    finite = np.isfinite(R_top1).all(axis=(1, 2))
    oracle = rotation_errors_deg(R_top1[finite] @ oracle_alignment(R_top1[finite], R_gt[finite]), R_gt[finite]) \
        if finite.any() else np.array([180.0])
    over = acc30_over_aligners(R_top1, R_gt, kind)
    return {"acc30_over_aligners": over, "acc30_mean_over_aligners": over[0],
            "acc30_seed_aligned": float(np.mean(seed_err < 30)) if keep.any() else 0.0,
            "acc30_oracle_alignment": float(np.sum(oracle < 30) / n)}


def zero_annotation(tests: TestSet, hyps, seed: int, kind: AlignmentKind = DEFAULT_ALIGNMENT_KIND):
    """The zero-annotation protocol: the seed's aligner image aligns the frame and is left out; diagnostics of
    the aligner's choice and of the frame's best possible alignment."""
    R = stack_hypotheses(hyps)
    n = len(R)
    aligner = seed_aligner(n, seed)
    metrics, rows, errors = score_protocol(tests.ids, _aligned(R, tests.rotations, aligner, kind), tests.rotations,
                                           "zero_annotation", tests.category, np.arange(n) != aligner, aligner,
                                           _scores(hyps, R.shape[1]))
    metrics = metrics.model_copy(update={"aligner_image": tests.ids[aligner],
                                         **alignment_diagnostics(tests, hyps, aligner, kind)})
    return metrics, rows, errors


def _scores(hyps, k: int) -> np.ndarray:
    out = np.zeros((len(hyps), k))
    for i, h in enumerate(hyps):
        out[i, :len(h)] = [x.score for x in h]
    return out


def run(params: dict[str, Any], ws: Workspace, shard: str | None = None) -> StageManifest:
    started = time.time()
    base, cfg = BaseConfig.from_params(params), Config.from_params(params)
    set_threads(base)
    out = ws.stage_dir(STAGE)
    out.mkdir(parents=True, exist_ok=True)
    tests = test_set(ws, base.category, cfg.max_images)
    require_usable(STAGE, len(tests), "test images")
    search = SearchSettings.from_section(cfg.model_dump())
    rows: list[PredictionRow] = []
    results: list[ProtocolMetrics] = []
    errors: dict[str, np.ndarray] = {}
    crops_for_pictures, seconds_per_image, grid = None, None, None
    skipped = {}
    for protocol in cfg.protocols:
        folder = model_folder(ws, MODEL_OF[protocol])
        if not is_model_folder(folder):
            if protocol == "upper_bound":  # real data, or upper_bound.enabled = false
                skipped[protocol] = "no upper-bound model (a real-data source, or upper_bound.enabled is false)"
                continue
            raise RuntimeError(f"stage '{STAGE}': {folder} holds no category model; run stage "
                               f"'{MODEL_OF[protocol]}' first")
        model = load_category_model(folder)
        reusable = grid is not None and np.array_equal(grid[0], model.vertices)
        estimator = PoseEstimator(model, search, grid=grid[1] if reusable else None)
        grid = (model.vertices, estimator.grid)  # same icosphere and camera: the pose grid is built once
        t0 = time.time()
        hyps, crops = estimate_test_set(estimator, tests, cfg.crop)
        if protocol == "zero_annotation":
            seconds_per_image = (time.time() - t0) / len(tests)
            metrics, proto_rows, errs = zero_annotation(tests, hyps, base.seed, cfg.alignment)
            crops_for_pictures = (crops, estimator.camera)
        else:  # in the object frame as it is, and under the same one-image alignments as zero-annotation
            R = stack_hypotheses(hyps)
            metrics, proto_rows, errs = score_protocol(tests.ids, R, tests.rotations, protocol, tests.category,
                                                       scores=_scores(hyps, R.shape[1]))
            aligner = seed_aligner(len(tests), base.seed)
            metrics = metrics.model_copy(update={"aligner_image": tests.ids[aligner],
                                                 **alignment_diagnostics(tests, hyps, aligner, cfg.alignment)})
            crops_for_pictures = crops_for_pictures or (crops, estimator.camera)
            seconds_per_image = seconds_per_image or (time.time() - t0) / len(tests)
        results.append(metrics)
        rows += proto_rows
        errors[protocol] = errs
    write_rows(out / "predictions.parquet", rows, PredictionRow)
    report = Metrics.of(results, mode=cfg.mode, crop=cfg.crop, alignment=cfg.alignment,
                        ratio_to_upper_bound=_ratio(results))
    atomic_write_text(ws.root / "artifacts" / "metrics.json", report.model_dump_json(indent=2))
    if crops_for_pictures is not None:
        write_pictures(ws, out, tests, rows, errors, *crops_for_pictures, cfg.overlays)
    result = StageResult(outputs=[out / "predictions.parquet", ws.root / "artifacts" / "metrics.json"])
    result.counts = {"test_images": len(tests), "segmented": sum(t.segmented for t in tests.images)}
    result.counts |= {f"skipped_{p}": 1 for p in skipped}
    manifest = finish_stage(ws, STAGE, {"base": base.model_dump(), STAGE: cfg.model_dump()}, result, started,
                            {"predictions": PredictionRow.SCHEMA_VERSION, "metrics": Metrics.SCHEMA_VERSION})
    record_run_info(out, seconds_per_image=round(seconds_per_image or 0.0, 5))
    return manifest


def _ratio(results: list[ProtocolMetrics]) -> float | None:
    """Zero-annotation over upper bound, like for like: Acc30 averaged over every choice of the aligner image."""
    by = {r.protocol: r for r in results}
    za, ub = by.get("zero_annotation"), by.get("upper_bound")
    if za is None or ub is None or not ub.acc30_over_aligners or ub.acc30_over_aligners[0] <= 0:
        return None
    return za.acc30_over_aligners[0] / ub.acc30_over_aligners[0]

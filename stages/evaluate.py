"""Stage `evaluate`: render-and-compare pose estimation on the held-out test images (DESIGN §1 step 6, §8).

Protocols: zero-annotation (one annotated test image, drawn by the seed and left out of the scores, aligns the
learned frame with the object frame) and, measured in the same run, the upper bound (the same training code on
exact views with true poses). Test images are cropped with their object centre and scale known, as the
evaluation protocol of NeMo and the paper assumes.
"""

from __future__ import annotations

import csv
import time
from pathlib import Path
from typing import Any, ClassVar, Literal

import cv2
import numpy as np
import torch
from pydantic import Field, field_validator

from meshpose.backends.crop import CropTransform
from meshpose.geometry.pose import rotmat_to_pascal_pose
from meshpose.imageio import read_image_rgb
from meshpose.metrics import alignment_from_one, oracle_alignment, rotation_errors_deg, summarize_errors
from meshpose.model.camera import VirtualCamera
from schemas.evaluate import Metrics, PredictionRow, ProtocolMetrics
from schemas.io import atomic_write_bytes, atomic_write_text
from schemas.manifest import StageManifest
from schemas.merge import CATEGORY_MESH_NPZ
from schemas.npz import read_npz
from schemas.parquet import read_rows, write_rows
from schemas.prepare import GtPoseRow, HiddenInstanceRow, ImageRow
from stages.base import BaseConfig, StageConfig, StageResult, Workspace, check_grid, finish_stage, require_usable
from stages.checkpoints import load_encoder

STAGE = "evaluate"
Protocol = Literal["zero_annotation", "upper_bound"]


class Config(StageConfig):
    SECTION: ClassVar[str] = STAGE
    mode: Literal["fast", "reference"] = Field("fast", description="'fast': precomputed pose grid + refinement; "
                                                                   "'reference': NeMo-style rasterised search")
    protocols: list[Protocol] = Field(["zero_annotation", "upper_bound"], description="what to measure")
    azimuth_step_deg: float = Field(7.5, gt=0, le=90, description="fast mode: grid azimuth step")
    elevation_deg: tuple[float, float, float] = Field((-60.0, 75.0, 7.5), description="fast mode: (low, high, "
                                                                                      "step) of grid elevations")
    theta_deg: tuple[float, float, float] = Field((-45.0, 45.0, 7.5), description="fast mode: (low, high, step) "
                                                                                  "of grid in-plane rotations")
    top_k: int = Field(3, ge=1, description="hypotheses kept per image")
    refine_steps: int = Field(30, ge=0, description="gradient steps refining each of the top-k")
    background_weight: float = Field(
        0.0, ge=0, description="fast mode: weight of NeMo's clutter score (best match among the clutter features "
                               "kept in training) subtracted from each vertex's similarity; 0 = off")
    max_images: int | None = Field(None, ge=1, description="evaluate only the first N test images")
    overlays: int = Field(6, ge=0, description="pose-overlay PNGs written for the first N test images")

    @field_validator("elevation_deg")
    @classmethod
    def _elevation_grid(cls, v):
        return check_grid(v, limit=90.0)

    @field_validator("theta_deg")
    @classmethod
    def _theta_grid(cls, v):
        return check_grid(v, limit=180.0)


def run(params: dict[str, Any], ws: Workspace, shard: str | None = None) -> StageManifest:
    started = time.time()
    base, cfg = BaseConfig.from_params(params), Config.from_params(params)
    from stages.train import set_threads

    set_threads(base)
    out = ws.stage_dir(STAGE)
    out.mkdir(parents=True, exist_ok=True)
    tests = load_test_set(ws, cfg.max_images)
    require_usable(STAGE, len(tests["ids"]), "test images")
    encoder, settings = load_encoder(ws.stage_dir("merge") / "encoder.pt")
    mesh = read_npz(ws.stage_dir("merge") / "category_mesh.npz", CATEGORY_MESH_NPZ)
    camera = VirtualCamera(image_size=settings["image_size"], focal_px=settings["focal_px"],
                           distance=settings["distance"], feature_stride=settings["stride"])
    crops = crop_test_images(tests, camera)
    estimator = PoseEstimatorRun(cfg, camera, mesh["vertices"], mesh["faces"])

    rows: list[PredictionRow] = []
    results: list[ProtocolMetrics] = []
    errors_by_protocol: dict[str, np.ndarray] = {}
    t0 = time.time()
    hyps = estimator.estimate_all(encoder, mesh["features"], crops, mesh["clutter"])
    seconds_per_image = (time.time() - t0) / len(crops)
    if "zero_annotation" in cfg.protocols:
        metrics, proto_rows, errs = zero_annotation(tests, hyps, base, base.category)
        results.append(metrics)
        rows += proto_rows
        errors_by_protocol["zero_annotation"] = errs
    if "upper_bound" in cfg.protocols:
        ub = upper_bound_hypotheses(ws, params, base, estimator, crops)
        if ub is not None:
            metrics, proto_rows, errs = score_without_alignment(tests, ub, "upper_bound", base.category)
            results.append(metrics)
            rows += proto_rows
            errors_by_protocol["upper_bound"] = errs
    write_rows(out / "predictions.parquet", rows, PredictionRow)
    ratio = _ratio(results)
    report = Metrics(results=results, seconds_per_image=seconds_per_image, mode=cfg.mode, ratio_to_upper_bound=ratio)
    atomic_write_text(ws.root / "artifacts" / "metrics.json", report.model_dump_json(indent=2))
    write_plots(ws, out, tests, rows, errors_by_protocol, crops, camera, cfg.overlays)
    result = StageResult(outputs=[out / "predictions.parquet", ws.root / "artifacts" / "metrics.json"])
    result.counts = {"test_images": len(tests["ids"])}
    return finish_stage(ws, STAGE, {"base": base.model_dump(), STAGE: cfg.model_dump()}, result, started,
                        {"predictions": PredictionRow.SCHEMA_VERSION})


# ------------------------------------------------------------------------------------------------ test data
def load_test_set(ws: Workspace, max_images: int | None) -> dict[str, Any]:
    """Test images with their ground truth and photo camera (synthetic source: hidden/instances.parquet)."""
    images = [r for r in read_rows(ws.stage_dir("prepare") / "images.parquet", ImageRow) if r.split == "test"]
    images = images[:max_images] if max_images else images
    hidden = ws.hidden_dir("prepare")
    gt = {r.image_id: r for r in read_rows(hidden / "gt_poses.parquet", GtPoseRow)}
    cams = {r.image_id: r for r in read_rows(hidden / "instances.parquet", HiddenInstanceRow)} \
        if (hidden / "instances.parquet").exists() else {}
    ids, pictures, R_gt, centres, scales, azimuths = [], [], [], [], [], []
    for row in images:
        g = gt[row.image_id]
        loaded = read_image_rgb(ws.resolve(row.path))
        cam = cams.get(row.image_id)
        if cam is None:  # real data: centre and scale from the box
            x0, y0, x1, y1 = row.box
            centres.append(((x0 + x1) / 2, (y0 + y1) / 2))
            scales.append(("box", max(x1 - x0, y1 - y0)))
        else:
            centres.append((cam.principal_u, cam.principal_v))
            scales.append(("camera", cam.focal_px / g.distance))
        ids.append(row.image_id)
        pictures.append(loaded.image)
        R_gt.append(np.reshape(g.rotation, (3, 3)))
        azimuths.append(g.azimuth_deg)
    return {"ids": ids, "images": pictures, "R_gt": np.array(R_gt), "centres": centres, "scales": scales,
            "azimuth_deg": np.array(azimuths)}


def crop_test_images(tests: dict[str, Any], camera: VirtualCamera) -> np.ndarray:
    """Crop each test image so the object appears as the virtual camera would see it (known centre and scale).

    Returns (N, S, S, 3) uint8 with white outside the photo."""
    S = camera.image_size
    target = camera.focal_px / camera.distance  # pixels per object unit at the object's centre
    crops = []
    for image, (cu, cv), (kind, value) in zip(tests["images"], tests["centres"], tests["scales"], strict=True):
        s = target / value if kind == "camera" else 0.78 * S / value
        transform = CropTransform(s, S / 2 - s * cu, S / 2 - s * cv)
        src = cv2.GaussianBlur(image, (0, 0), 0.4 / s) if s < 0.8 else image
        crops.append(cv2.warpAffine(src, transform.cv2_matrix(), (S, S), flags=cv2.INTER_LINEAR,
                                    borderMode=cv2.BORDER_CONSTANT, borderValue=(255, 255, 255)))
    return np.stack(crops)


# ----------------------------------------------------------------------------------------------- estimation
class PoseEstimatorRun:
    """Pose estimation of many images against one neural mesh, in the configured mode."""

    def __init__(self, cfg: Config, camera: VirtualCamera, vertices: np.ndarray, faces: np.ndarray):
        from meshpose.model.pose_search import PoseGrid

        self.cfg, self.camera, self.vertices, self.faces = cfg, camera, vertices, faces
        self.grid = None
        if cfg.mode == "fast":
            self.grid = PoseGrid.build(vertices, camera, np.arange(0.0, 360.0, cfg.azimuth_step_deg),
                                       _arange(cfg.elevation_deg), _arange(cfg.theta_deg))

    def estimate_all(self, encoder, features: np.ndarray, crops: np.ndarray,
                     clutter: np.ndarray | None = None) -> list[list]:
        """Top-k hypotheses (meshpose.model.pose_search.PoseHypothesis) per crop, best first.

        features: (K, d) vertex features; crops: (N, S, S, 3) uint8; clutter: optional (C, d) clutter features
        (used when ``background_weight`` > 0)."""
        from meshpose.model.trainer import extract_features

        feats = torch.as_tensor(np.asarray(features, np.float32))
        use_clutter = self.cfg.background_weight > 0 and clutter is not None and len(clutter) > 0
        clutter_t = torch.as_tensor(np.asarray(clutter, np.float32)) if use_clutter else None
        maps = extract_features(encoder, crops, batch_size=16)
        out = []
        for fmap in maps:
            out.append(self._one(fmap, feats, clutter_t))
        return out

    def _one(self, fmap: torch.Tensor, feats: torch.Tensor, clutter: torch.Tensor | None = None) -> list:
        if self.cfg.mode == "fast":
            from meshpose.model.pose_search import estimate_pose

            return estimate_pose(fmap, self.vertices, feats, self.camera, self.grid, top_k=self.cfg.top_k,
                                 refine_steps=self.cfg.refine_steps, clutter_features=clutter,
                                 background_weight=self.cfg.background_weight)
        from meshpose.model.pose_reference import estimate_pose_reference

        return estimate_pose_reference(fmap, self.vertices, self.faces, feats, self.camera)


def _arange(spec: tuple[float, float, float]) -> np.ndarray:
    low, high, step = spec
    return np.arange(low, high + step / 2, step)


def upper_bound_hypotheses(ws: Workspace, params, base: BaseConfig, estimator: PoseEstimatorRun, crops):
    """Train the upper-bound mesh (exact views, true poses) and estimate the test poses with it; None when the
    source has no hidden shapes (real data)."""
    if not (ws.hidden_dir("prepare") / "shapes").is_dir():
        return None
    from stages.generate import Config as GenerateSection
    from stages.superres import Config as SuperresSection
    from stages.train import Config as TrainSection
    from stages.train import train_with_progress, trainer_config
    from stages.upper_bound import exact_training_views

    images, rotations = exact_training_views(ws, GenerateSection.from_params(params),
                                             SuperresSection.from_params(params), base.category)
    train_cfg = trainer_config(TrainSection.from_params(params), base)
    result = train_with_progress(images, np.zeros(len(images), np.int64), rotations, train_cfg,
                                 "train upper bound", num_meshes=1)
    clutter = result.clutter_bank.features.detach().cpu().numpy() if result.clutter_bank is not None else None
    return estimator.estimate_all(result.encoder, result.features[0].detach().cpu().numpy(), crops, clutter)


# ------------------------------------------------------------------------------------------------ scoring
def _rotations(hyps: list[list]) -> np.ndarray:
    """(N, k, 3, 3) predicted rotations, NaN where an image has fewer than k hypotheses."""
    k = max(len(h) for h in hyps)
    R = np.full((len(hyps), k, 3, 3), np.nan)
    for i, h in enumerate(hyps):
        for j, hyp in enumerate(h):
            R[i, j] = np.asarray(hyp.rotation, float)
    return R


def zero_annotation(tests, hyps, base: BaseConfig, category: str):
    R = _rotations(hyps)
    n = len(R)
    aligner = int(np.random.default_rng([base.seed, 11]).integers(n))
    A = alignment_from_one(R[aligner, 0], tests["R_gt"][aligner])
    keep = np.arange(n) != aligner
    metrics, rows, errors = _score(tests, R @ A, "zero_annotation", category, keep, aligner)
    # Diagnostics: how much the single aligner image matters, and the frame's best possible alignment.
    per_aligner = []
    for j in range(n):
        Aj = alignment_from_one(R[j, 0], tests["R_gt"][j])
        e = rotation_errors_deg(R[np.arange(n) != j, 0] @ Aj, tests["R_gt"][np.arange(n) != j])
        per_aligner.append(float(np.mean(e < 30)))
    oracle = rotation_errors_deg(R[:, 0] @ oracle_alignment(R[:, 0], tests["R_gt"]), tests["R_gt"])
    metrics = metrics.model_copy(update={
        "aligner_image": tests["ids"][aligner],
        "acc30_over_aligners": [float(np.mean(per_aligner)), float(np.min(per_aligner)), float(np.max(per_aligner))],
        "acc30_oracle_alignment": float(np.mean(oracle < 30))})
    return metrics, rows, errors


def score_without_alignment(tests, hyps, protocol: str, category: str):
    R = _rotations(hyps)
    return _score(tests, R, protocol, category, np.ones(len(R), bool), None)


def _score(tests, R_aligned: np.ndarray, protocol: str, category: str, keep: np.ndarray, aligner: int | None):
    R_gt = tests["R_gt"]
    err = rotation_errors_deg(R_aligned, R_gt[:, None])  # (N, k)
    summary = summarize_errors(err[keep, 0])
    top3 = float(np.mean(np.nanmin(err[keep, :3], axis=1) < 30.0)) if keep.any() else 0.0
    metrics = ProtocolMetrics(protocol=protocol, category=category, count=summary["count"], acc30=summary["acc30"],
                              acc10=summary["acc10"], median_deg=summary["median_deg"], acc30_top3=top3)
    rows = []
    for i, image_id in enumerate(tests["ids"]):
        for rank in range(R_aligned.shape[1]):
            Rk = R_aligned[i, rank]
            if not np.isfinite(Rk).all():
                continue
            a, e, t = rotmat_to_pascal_pose(Rk)
            rows.append(PredictionRow(image_id=image_id, protocol=protocol, rank=rank, rotation=Rk.ravel().tolist(),
                                      azimuth_deg=float(np.degrees(a)), elevation_deg=float(np.degrees(e)),
                                      theta_deg=float(np.degrees(t)), score=0.0, error_deg=float(err[i, rank]),
                                      aligner=aligner == i))
    return metrics, rows, err[keep, 0]


def _ratio(results: list[ProtocolMetrics]) -> float | None:
    by = {r.protocol: r for r in results}
    if "zero_annotation" in by and "upper_bound" in by and by["upper_bound"].acc30 > 0:
        return by["zero_annotation"].acc30 / by["upper_bound"].acc30
    return None


# ------------------------------------------------------------------------------------------------- pictures
def write_plots(ws: Workspace, out: Path, tests, rows: list[PredictionRow], errors_by_protocol, crops, camera,
                overlays: int) -> None:
    from meshpose.viz import azimuth_scatter_png, draw_pose_axes, error_histogram_png

    plots = ws.root / "artifacts" / "plots"
    plots.mkdir(parents=True, exist_ok=True)
    best = [r for r in rows if r.rank == 0 and r.protocol == "zero_annotation" and not r.aligner]
    true_az = dict(zip(tests["ids"], tests["azimuth_deg"], strict=True))
    _write_csv(plots / "errors.csv", ["image_id", "error_deg"], [(r.image_id, r.error_deg) for r in best])
    _write_csv(plots / "azimuth.csv", ["true_azimuth_deg", "predicted_azimuth_deg"],
               [(true_az[r.image_id], r.azimuth_deg) for r in best])
    if errors_by_protocol:
        error_histogram_png(errors_by_protocol, out / "errors.png")
    if best:
        azimuth_scatter_png([true_az[r.image_id] for r in best], [r.azimuth_deg for r in best],
                            out / "azimuth.png", "zero-annotation")
    index = {image_id: i for i, image_id in enumerate(tests["ids"])}
    for r in best[:overlays]:
        crop = crops[index[r.image_id]]
        drawn = draw_pose_axes(crop, np.reshape(r.rotation, (3, 3)), camera.distance, camera.focal_px,
                               camera.principal)
        cv2.putText(drawn, f"{r.error_deg:.0f} deg", (3, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
        ok, data = cv2.imencode(".png", cv2.cvtColor(drawn, cv2.COLOR_RGB2BGR))
        if ok:
            atomic_write_bytes(out / f"overlay_{r.image_id}.png", data.tobytes())


def _write_csv(path: Path, header: list[str], rows) -> None:
    import io

    buf = io.StringIO()
    writer = csv.writer(buf)
    writer.writerow(header)
    writer.writerows(rows)
    atomic_write_text(path, buf.getvalue())

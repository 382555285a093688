"""Pose-estimation metrics: geodesic error, Acc30 / Acc10 / median, frame alignment, and the scoring of a
protocol's hypotheses into its table rows (``schemas.evaluate``), shared by evaluate and the annotated protocols."""

from __future__ import annotations

from typing import Literal, get_args

import numpy as np
from scipy.spatial.transform import Rotation

from meshpose.geometry.pose import geodesic_distance
from meshpose.geometry.so3 import nearest_turn_about_up

__all__ = ["AlignmentKind", "ALIGNMENT_KINDS", "rotation_errors_deg", "summarize_errors", "alignment_from_one",
           "DEFAULT_ALIGNMENT_KIND", "oracle_alignment", "stack_hypotheses", "acc30_over_aligners", "score_protocol"]

AlignmentKind = Literal["rotation", "yaw"]
ALIGNMENT_KINDS: tuple[str, ...] = get_args(AlignmentKind)
# evaluate.alignment's default and `pipeline align --kind`'s (chosen on the validation split: BENCHMARKS.md
# "one-image alignment about up"); "rotation" is the paper's
DEFAULT_ALIGNMENT_KIND: AlignmentKind = "yaw"


def rotation_errors_deg(R_pred, R_gt) -> np.ndarray:
    """Geodesic error ‖logm(R_predᵀ·R_gt)‖_F/√2 in degrees; (N,3,3) × (N,3,3) → (N,).
    A missing prediction (a NaN rotation) counts as 180°."""
    R_pred, R_gt = np.asarray(R_pred, float), np.asarray(R_gt, float)
    err = np.degrees(geodesic_distance(np.nan_to_num(R_pred), R_gt))
    missing = ~np.isfinite(R_pred).all(axis=(-1, -2))
    return np.where(missing, 180.0, err)


def summarize_errors(errors_deg) -> dict[str, float]:
    """{'acc30', 'acc10', 'median_deg', 'count'} of (N,) errors in degrees (empty → zeros and NaN)."""
    e = np.asarray(errors_deg, float)
    if e.size == 0:
        return {"acc30": 0.0, "acc10": 0.0, "median_deg": float("nan"), "count": 0}
    return {"acc30": float(np.mean(e < 30.0)), "acc10": float(np.mean(e < 10.0)),
            "median_deg": float(np.median(e)), "count": int(e.size)}


def alignment_from_one(R_pred_one, R_gt_one, kind: AlignmentKind = DEFAULT_ALIGNMENT_KIND) -> np.ndarray:
    """The zero-annotation protocol's R_align from one annotated image: the learned frame relates to the
    object frame by a fixed rotation A with R_gt = R_pred·A, so A = R_predᵀ·R_gt. Apply as ``R_pred @ A``.

    kind: ``"rotation"`` — that A (the paper: the aligner's whole error, elevation and roll included, passes to
    every image it aligns); ``"yaw"`` — the turn about up nearest it (``nearest_turn_about_up``): both frames are
    upright (the learned frame is an instance frame, levelled by orbit calibration), so one image need only fix
    the azimuth offset."""
    A = np.asarray(R_pred_one, np.float64).T @ np.asarray(R_gt_one, np.float64)
    if kind == "rotation":
        return A
    if kind == "yaw":
        return nearest_turn_about_up(A)
    raise ValueError(f"alignment kind must be one of {ALIGNMENT_KINDS}, got {kind!r}")


def oracle_alignment(R_pred, R_gt) -> np.ndarray:
    """Diagnostic only (never a reported result): the single A minimising Σ‖R_pred·A − R_gt‖_F² over all images,
    i.e. the projection of mean(R_predᵀ·R_gt) onto SO(3). Measures the learned frame's intrinsic consistency."""
    M = np.einsum("nji,njk->ik", np.asarray(R_pred, float), np.asarray(R_gt, float))
    return Rotation.from_matrix(_project_so3(M)).as_matrix()


def _project_so3(M: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def stack_hypotheses(hyps: list[list]) -> np.ndarray:
    """Per-image hypothesis lists (objects with a ``rotation``) → (N, k, 3, 3) float64, NaN where an image has
    fewer than k (a missing hypothesis scores as 180°)."""
    k = max([len(h) for h in hyps] + [1])
    R = np.full((len(hyps), k, 3, 3), np.nan)
    for i, h in enumerate(hyps):
        for j, hyp in enumerate(h):
            R[i, j] = np.asarray(hyp.rotation, float)
    return R


def acc30_over_aligners(R_top1, R_gt, kind: AlignmentKind = DEFAULT_ALIGNMENT_KIND) -> list[float]:
    """[mean, min, max] over every choice j of the aligner image of the Acc30 of the others aligned by j
    (:func:`alignment_from_one` of ``kind``). R_top1, R_gt: (N, 3, 3)."""
    R_top1, R_gt = np.asarray(R_top1, float), np.asarray(R_gt, float)
    n = len(R_gt)
    if n < 2:
        return [0.0, 0.0, 0.0]
    per = []
    for j in range(n):
        others = np.arange(n) != j
        if not np.isfinite(R_top1[j]).all():  # a missing top-1 aligns nothing
            per.append(0.0)
            continue
        e = rotation_errors_deg(R_top1[others] @ alignment_from_one(R_top1[j], R_gt[j], kind), R_gt[others])
        per.append(float(np.mean(e < 30)))
    return [float(np.mean(per)), float(np.min(per)), float(np.max(per))]


def score_protocol(image_ids: list[str], R_pred, R_gt, protocol: str, category: str, keep=None,
                   aligner: int | None = None, scores=None):
    """Score one protocol's (aligned) hypotheses against the ground truth.

    Args:
        image_ids: the N test images. R_pred: (N, k, 3, 3) hypotheses best first, in the object frame (NaN =
            missing). R_gt: (N, 3, 3). keep: (N,) bool, the images scored (default all; the zero-annotation
            aligner is left out). aligner: index of the image that aligned the frame, if any. scores: optional
            (N, k) hypothesis scores recorded in the rows.
    Returns:
        (schemas.evaluate.ProtocolMetrics, [PredictionRow] every hypothesis of every image, (n_kept,) top-1 errors
        in degrees).
    """
    from meshpose.geometry.pose import rotmat_to_pascal_pose
    from schemas.evaluate import PredictionRow, ProtocolMetrics

    R_pred, R_gt = np.asarray(R_pred, float), np.asarray(R_gt, float)
    keep = np.ones(len(R_gt), bool) if keep is None else np.asarray(keep, bool)
    err = rotation_errors_deg(R_pred, R_gt[:, None])  # (N, k)
    summary = summarize_errors(err[keep, 0])
    top3 = float(np.mean(np.nanmin(err[keep, :3], axis=1) < 30.0)) if keep.any() else 0.0
    metrics = ProtocolMetrics(protocol=protocol, category=category, count=summary["count"], acc30=summary["acc30"],
                              acc10=summary["acc10"], median_deg=summary["median_deg"], acc30_top3=top3)
    rows = []
    for i, image_id in enumerate(image_ids):
        for rank in range(R_pred.shape[1]):
            Rk = R_pred[i, rank]
            if not np.isfinite(Rk).all():
                continue
            a, e, t = rotmat_to_pascal_pose(Rk)
            rows.append(PredictionRow(image_id=image_id, protocol=protocol, rank=rank, rotation=Rk.ravel().tolist(),
                                      azimuth_deg=float(np.degrees(a)), elevation_deg=float(np.degrees(e)),
                                      theta_deg=float(np.degrees(t)),
                                      score=0.0 if scores is None else float(scores[i][rank]),
                                      error_deg=float(err[i, rank]),
                                      aligner=aligner == i))
    return metrics, rows, err[keep, 0]

"""Photos against exact renders: is the front/back confusion the photo's look, or the unseen shapes?
(diagnostic; reads ground truth — never a pipeline stage).

    python benchmarks/bench_domain_gap.py WORKSPACE [WORKSPACE ...] [--protocols upper_bound]   # after evaluate

For each test image it estimates the pose three times with each trained model (the upper bound's; the zero-annotation
category mesh's, aligned by every choice of the aligner image as evaluate's headline): once from the photo's known
crop (what evaluate scores) and once from an exact render of the same hidden shape at the same true pose by the
emulator's renderer (``meshpose.synth.render_views``: flat paint on white, no specular light, shadow, noise or
JPEG — the look of the views the upper bound trains on), framed as the known crop frames the photo (the
photo's camera distance, the virtual camera's pixels per unit); and once more from such a render of a training
shape (the training images' shapes in turn) at the same pose. Prints, per model and input, Acc30 and the share of
front/back flips (errors > 150°). Photo against render: the photo's look; render against seen-shape render: the
shapes the models never saw.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from meshpose.inference.gather import padded_similarity
from meshpose.inference.model import load_category_model
from meshpose.inference.predictor import PoseEstimator, SearchSettings
from meshpose.inference.scoring import score_rotations
from meshpose.metrics import acc30_over_aligners, alignment_from_one, rotation_errors_deg, stack_hypotheses
from meshpose.synth import Shape, render_views
from schemas.npz import read_npz
from schemas.parquet import read_rows
from schemas.prepare import SHAPE_NPZ, GtPoseRow, HiddenInstanceRow
from stages.base import Workspace
from stages.catalog.configs import stage_config
from stages.catalog.images import training_segments
from stages.catalog.models import model_folder
from stages.catalog.test_split import test_set

MODELS = {"upper_bound": "upper_bound", "zero_annotation": "merge"}  # protocol → the stage whose model it is


def exact_renders(ws: Workspace, tests, camera, shapes: str = "own") -> np.ndarray:
    """(N, S, S, 3) uint8: a hidden shape at each test image's true rotation, rendered flat on white, centred, at
    the photo's camera distance and the virtual camera's pixels per unit (as the known crop frames it).
    ``shapes``: 'own' = each test image's own (unseen) shape; 'training' = the training images' shapes in turn
    (the shapes the models were trained on, at the test poses)."""
    hidden = ws.hidden_dir("prepare")
    shape_of = {r.image_id: r.shape_id for r in read_rows(hidden / "instances.parquet", HiddenInstanceRow)}
    distance = {r.image_id: r.distance for r in read_rows(hidden / "gt_poses.parquet", GtPoseRow)}
    seen = [shape_of[r.image_id] for r in training_segments(ws)]
    out = []
    for n, t in enumerate(tests.images):
        shape_id = shape_of[t.image_id] if shapes == "own" else seen[n % len(seen)]
        shape = Shape(name=shape_id, category=tests.category, **read_npz(hidden / "shapes" / f"{shape_id}.npz",
                                                                           SHAPE_NPZ))
        d = distance[t.image_id]
        rgb, _ = render_views(shape, t.rotation[None], camera.image_size, camera.focal_px / camera.distance * d, d)
        out.append(np.clip(np.rint(rgb[0] * 255.0), 0, 255).astype(np.uint8))
    return np.stack(out)


def true_pose_wins(estimator: PoseEstimator, feature_map, R_pred: np.ndarray, R_true: np.ndarray) -> bool:
    """Whether the search's own score (similarity less the clutter term) is higher near the true rotation (its
    best of 512 rotations within 10°, since the prediction is a refined local maximum) than at the predicted one:
    True = the search missed a better pose; False = the features prefer the wrong one."""
    fmap = np.asarray(feature_map, np.float32)
    flat = padded_similarity(fmap, estimator.features, estimator.search_clutter, estimator.search.background_weight)
    near = np.concatenate([R_true[None], NEAR_TURNS @ R_true])
    scores = np.asarray(score_rotations(flat, fmap.shape[1:], np.asarray(estimator.model.vertices, np.float32),
                                        np.concatenate([near, R_pred[None]]).astype(np.float32), estimator.camera))
    return bool(scores[:-1].max() > scores[-1])


def _ball(n: int, radius: float) -> np.ndarray:
    """(n, 3) rotation vectors uniform in the ball of ``radius`` radians (a fixed draw)."""
    rng = np.random.default_rng(0)
    v = rng.standard_normal((n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True) * radius * rng.random((n, 1)) ** (1 / 3)


NEAR_TURNS = Rotation.from_rotvec(_ball(512, np.radians(10.0))).as_matrix()  # (512, 3, 3), within 10° of identity


def report(ws: Workspace, protocols: list[str]) -> list[str]:
    base = stage_config(ws, "evaluate")
    tests = test_set(ws, base["base"]["category"])
    search = SearchSettings.from_section(base["evaluate"])
    lines, inputs_by_camera = [], {}
    for protocol in protocols:
        stage = MODELS[protocol]
        estimator = PoseEstimator(load_category_model(model_folder(ws, stage)), search)
        cam = estimator.camera
        key = (cam.image_size, cam.focal_px, cam.distance)
        if key not in inputs_by_camera:  # the models share a camera, so their inputs are made once
            inputs_by_camera[key] = {"photo (known crop)": tests.known_crops(cam),
                                     "exact render": exact_renders(ws, tests, cam),
                                     "render, seen shape": exact_renders(ws, tests, cam, "training")}
        inputs = inputs_by_camera[key]
        for name, crops in inputs.items():
            maps = estimator.model.feature_maps(crops)
            R = stack_hypotheses(estimator.estimate_maps(maps))[:, 0]
            extra = ""
            if protocol == "upper_bound":
                errors = rotation_errors_deg(R, tests.rotations)
                acc30 = float(np.mean(errors < 30))
                flips = np.flatnonzero(errors > 150)
                missed = sum(true_pose_wins(estimator, maps[i], R[i], tests.rotations[i]) for i in flips)
                extra = f"  flips where the true pose scores higher (search misses) {missed}/{len(flips)}"
            else:  # the learned frame: every test image in turn aligns it (evaluate's headline)
                acc30 = acc30_over_aligners(R, tests.rotations)[0]
                R_gt, others = tests.rotations, [np.arange(len(R)) != a for a in range(len(R))]
                errors = np.concatenate([rotation_errors_deg(R @ alignment_from_one(R[a], R_gt[a]), R_gt)[keep]
                                         for a, keep in enumerate(others)])
            lines.append(f"{ws.root} {protocol:15s} {name:19s} Acc30 {acc30:.3f}  flips (>150°) "
                         f"{np.mean(errors > 150):.3f}  30–150° {np.mean((errors > 30) & (errors <= 150)):.3f}  "
                         f"median {np.median(errors):.1f}°{extra}")
    return lines


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("workspaces", nargs="+")
    ap.add_argument("--protocols", nargs="+", choices=list(MODELS), default=list(MODELS))
    args = ap.parse_args()
    for arg in args.workspaces:
        print("\n".join(report(Workspace(Path(arg)), args.protocols)), flush=True)


if __name__ == "__main__":
    main()

"""The exported estimator against the torch model it came from: speed on this machine, agreement, folder size.

    python benchmarks/bench_exported.py --model artifacts/merge --images 'artifacts/prepare/images/test_*.png'

Exports ``--model`` to a scratch folder (``pipeline export estimator``), then predicts every image with both
(``PoseEstimator.predict``, top 3: locate by segmentation, the fit search over 11 crops, the fast search) and
times, after one warm-up image each: whole predictions per second, and the encoder alone on batches of 16
crops. Agreement: the angle between the two top-1 rotations per image, and the largest score difference.
Prints one JSON object.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from meshpose.geometry.pose import geodesic_distance
from meshpose.inference.exported import export_estimator
from meshpose.inference.predictor import PoseEstimator


def _timed_predictions(estimator: PoseEstimator, images: list[str]):
    estimator.predict(images[0], top_k=3)
    started = time.perf_counter()
    out = [estimator.predict(path, top_k=3) for path in images]
    return out, len(images) / (time.perf_counter() - started)


def _encoder_rate(estimator: PoseEstimator, repeats: int = 5) -> float:
    S = estimator.camera.image_size
    crops = np.random.default_rng(0).integers(0, 256, (16, S, S, 3), dtype=np.uint8)
    estimator.model.feature_maps(crops)
    started = time.perf_counter()
    for _ in range(repeats):
        estimator.model.feature_maps(crops)
    return 16 * repeats / (time.perf_counter() - started)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, required=True)
    ap.add_argument("--images", required=True, help="a glob of photos")
    ap.add_argument("--exported", type=Path, default=None, help="where to export (default: a scratch folder)")
    args = ap.parse_args()
    images = sorted(glob.glob(args.images))
    if not images:
        raise SystemExit(f"no images match {args.images}")
    target = args.exported or Path(tempfile.mkdtemp(prefix="estimator_"))
    started = time.perf_counter()
    export_estimator(args.model, target)
    export_s = time.perf_counter() - started
    torch_model, exported = PoseEstimator.load(args.model), PoseEstimator.load(target)
    torch_hyps, torch_rate = _timed_predictions(torch_model, images)
    onnx_hyps, onnx_rate = _timed_predictions(exported, images)
    gaps = [float(np.degrees(geodesic_distance(a[0].rotation, b[0].rotation))) for a, b in zip(torch_hyps, onnx_hyps,
                                                                                               strict=True)]
    manifest = json.loads((target / "estimator.json").read_text())
    folder_mib = sum(p.stat().st_size for p in target.iterdir()) / 2**20
    print(json.dumps({
        "images": len(images), "cpu_threads": os.cpu_count(), "export_s": round(export_s, 1),
        "exporter": manifest["exporter"], "folder_mib": round(folder_mib, 2),
        "files_kib": {p.name: round(p.stat().st_size / 1024) for p in sorted(target.iterdir())},
        "predict_images_per_s": {"torch": round(torch_rate, 2), "exported": round(onnx_rate, 2)},
        "encoder_crops_per_s": {"torch": round(_encoder_rate(torch_model), 1),
                                "exported": round(_encoder_rate(exported), 1)},
        "top1_gap_deg": {"median": round(float(np.median(gaps)), 5), "max": round(max(gaps), 5),
                         "within_0.5": sum(g < 0.5 for g in gaps)},
        "max_top1_score_gap": float(max(abs(a[0].score - b[0].score) for a, b in zip(torch_hyps, onnx_hyps,
                                                                                     strict=True))),
    }, indent=1))


if __name__ == "__main__":
    main()

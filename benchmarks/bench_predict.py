"""`pipeline predict`'s crops against evaluate's, on a synthetic workspace after evaluate (diagnostic; reads ground
truth to score, as evaluate does).

    python benchmarks/bench_predict.py WORKSPACE [--fits 0.5,0.54,...]

evaluate crops each test photo at its known centre and scale; predict knows only the object's box (segmented from
the photo), whose size depends on the viewpoint. Rows: evaluate's known-scale crop; the box crop at each single
fit; and the fit search (the crop whose best hypothesis scores highest, PoseEstimator's default). Each row is
aligned by evaluate's aligner image (excluded), as the zero-annotation protocol does, and also reported as the mean
over every choice of the aligner.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from meshpose.inference.locate import FIT_SEARCH, crop_object, locate_object
from meshpose.inference.predictor import PoseEstimator
from meshpose.metrics import alignment_from_one, rotation_errors_deg
from stages.base import Workspace
from stages.catalog.test_split import test_set


def report(label: str, R: np.ndarray, G: np.ndarray, aligner: int) -> None:
    n = len(G)
    e = np.delete(rotation_errors_deg(R @ alignment_from_one(R[aligner], G[aligner]), G), aligner)
    over = [np.mean(np.delete(rotation_errors_deg(R @ alignment_from_one(R[j], G[j]), G), j) < 30) for j in range(n)]
    print(f"| {label} | {np.mean(e < 30):.3f} | {np.mean(e < 10):.3f} | {np.median(e):.2f} | {np.mean(over):.3f} |",
          flush=True)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("workspace", type=Path)
    ap.add_argument("--fits", default=",".join(str(f) for f in FIT_SEARCH))
    args = ap.parse_args()
    fits = [float(f) for f in args.fits.split(",")]
    ws = Workspace(args.workspace)
    est = PoseEstimator.load(args.workspace / "artifacts" / "merge")
    tests = test_set(ws, "car")
    G, cam = tests.rotations, est.camera
    pictures = [t.load() for t in tests.images]
    metrics = json.loads((args.workspace / "artifacts" / "metrics.json").read_text())
    aligner_id = metrics["zero_annotation"]["aligner_image"]  # metrics.json: one object per protocol
    k = tests.ids.index(aligner_id)
    boxes = [locate_object(image)[0] for image in pictures]
    print(f"{len(G)} test images, aligner {aligner_id}\n")
    print("| crop | acc30 | acc10 | median ° | acc30 mean over aligners |\n|---|---|---|---|---|")
    t0 = time.perf_counter()
    known = est.estimate_crops(tests.known_crops(cam), 1)
    report("evaluate: known centre and scale", np.array([h[0].rotation for h in known]), G, k)
    per_fit = {}
    for fit in fits:
        crops = np.stack([crop_object(image, box, cam, fit)[0]
                          for image, box in zip(pictures, boxes, strict=True)])
        per_fit[fit] = est.estimate_crops(crops, 1)
        report(f"box, fit {fit:.2f}", np.array([h[0].rotation for h in per_fit[fit]]), G, k)
    best = [max(fits, key=lambda f: per_fit[f][i][0].score) for i in range(len(G))]
    report(f"box, fit search over {len(fits)} fits (best score)",
           np.array([per_fit[best[i]][i][0].rotation for i in range(len(G))]), G, k)
    searching = PoseEstimator.load(args.workspace / "artifacts" / "merge", crop_fit=fits)
    t1 = time.perf_counter()
    predictions = [searching.estimate(image, top_k=3) for image in pictures]
    per_image = (time.perf_counter() - t1) / len(G)
    report("PoseEstimator.estimate (top-3, the same search)",
           np.array([p.hypotheses[0].rotation for p in predictions]), G, k)
    print(f"\nchosen fits: median {np.median(best):.2f}, range {min(best):.2f}–{max(best):.2f}; "
          f"PoseEstimator.estimate {per_image:.3f} s/image (segmentation, {len(fits)} crops, encoder, search); "
          f"{time.perf_counter() - t0:.1f} s in all")

if __name__ == "__main__":
    main()

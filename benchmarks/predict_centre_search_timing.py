"""Seconds per photo of `PoseEstimator.estimate` (what `pipeline predict` runs: segmentation, the fit search's crops,
the encoder, the searches, the silhouette term) without and with the centre search for box crops, and with the
consensus crop choice (`box_crop_choice='consensus'`: every fit with every centre shift).

    python benchmarks/predict_centre_search_timing.py WORKSPACE [--images N]

WORKSPACE: a default run's workspace (its test photos and `artifacts/merge`). No ground truth is read.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from meshpose.inference.predictor import PoseEstimator, SearchSettings  # noqa: E402
from stages.base import Workspace  # noqa: E402
from stages.catalog.test_split import test_set  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("workspace", type=Path)
    ap.add_argument("--images", type=int, default=None, help="time the first N test photos only (default: all)")
    args = ap.parse_args()
    images = [t.load() for t in test_set(Workspace(args.workspace), "car", args.images).images]
    shifts = SearchSettings().box_centre_shifts_px
    for label, search in [("box_centre_shifts_px []", SearchSettings(box_centre_shifts_px=(), box_crop_choice="best")),
                          (f"box_centre_shifts_px {list(shifts)}", SearchSettings(box_crop_choice="best")),
                          ("box_crop_choice consensus", SearchSettings(box_crop_choice="consensus"))]:
        estimator = PoseEstimator.load(args.workspace / "artifacts" / "merge", search)
        estimator.estimate(images[0])  # warm-up: first calls allocate
        started = time.perf_counter()
        for image in images:
            estimator.estimate(image)
        seconds = (time.perf_counter() - started) / len(images)
        print(f"{label}: {seconds:.3f} s per photo ({len(images)} photos)", flush=True)


if __name__ == "__main__":
    main()

"""Seconds per photo of `PoseEstimator.estimate` (what `pipeline predict` runs: segmentation, the fit search's crops,
the encoder, the searches, the silhouette term) without and with the centre search for box crops.

    python benchmarks/predict_centre_search_timing.py WORKSPACE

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
    args = ap.parse_args()
    images = [t.load() for t in test_set(Workspace(args.workspace), "car").images]
    for shifts in [(), SearchSettings().box_centre_shifts_px]:
        search = SearchSettings(box_centre_shifts_px=shifts)
        estimator = PoseEstimator.load(args.workspace / "artifacts" / "merge", search)
        estimator.estimate(images[0])  # warm-up: first calls allocate
        started = time.perf_counter()
        for image in images:
            estimator.estimate(image)
        seconds = (time.perf_counter() - started) / len(images)
        print(f"box_centre_shifts_px {list(shifts)}: {seconds:.3f} s per photo ({len(images)} photos)", flush=True)


if __name__ == "__main__":
    main()

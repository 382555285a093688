"""Seconds per photo of `PoseEstimator.estimate` (what `pipeline predict` runs: segmentation, the fit search's crops,
the encoder, the searches, the silhouette term) without and with the centre search for box crops, and with the
consensus crop choice (`box_crop_choice='consensus'`: every fit with every centre shift), with the default shifts
and with fewer (`--consensus-shifts`: each value one row, the magnitudes M,M,... giving the shifts −M…, 0, …M).

    python benchmarks/predict_centre_search_timing.py WORKSPACE [--images N] [--consensus-shifts 6 3 0 ...]

WORKSPACE: a default run's workspace (its test photos and `artifacts/merge`). No ground truth is read.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from benchmarks.box_crop_choice import shift_subset  # noqa: E402
from meshpose.inference.predictor import PoseEstimator, SearchSettings  # noqa: E402
from stages.base import Workspace  # noqa: E402
from stages.catalog.test_split import test_set  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("workspace", type=Path)
    ap.add_argument("--images", type=int, default=None, help="time the first N test photos only (default: all)")
    ap.add_argument("--consensus-shifts", nargs="*", default=[], metavar="M,M,...",
                    help="more consensus rows, each with box_centre_shifts_px = 0 and ± these pixels (6 → −6, 0, 6)")
    args = ap.parse_args()
    images = [t.load() for t in test_set(Workspace(args.workspace), "car", args.images).images]
    shifts = SearchSettings().box_centre_shifts_px
    rows = [("box_centre_shifts_px []", SearchSettings(box_centre_shifts_px=(), box_crop_choice="best")),
            (f"box_centre_shifts_px {list(shifts)}", SearchSettings(box_crop_choice="best")),
            ("box_crop_choice consensus", SearchSettings(box_crop_choice="consensus"))]
    for magnitudes in args.consensus_shifts:
        kept = shift_subset(magnitudes)
        rows.append((f"box_crop_choice consensus, box_centre_shifts_px {list(kept)}",
                     SearchSettings(box_crop_choice="consensus", box_centre_shifts_px=kept)))
    for label, search in rows:
        estimator = PoseEstimator.load(args.workspace / "artifacts" / "merge", search)
        estimator.estimate(images[0])  # warm-up: first calls allocate
        started = time.perf_counter()
        for image in images:
            estimator.estimate(image)
        seconds = (time.perf_counter() - started) / len(images)
        print(f"{label}: {seconds:.3f} s per photo ({len(images)} photos)", flush=True)


if __name__ == "__main__":
    main()

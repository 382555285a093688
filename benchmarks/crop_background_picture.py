"""The picture of evaluate.crop_background: front views as the upper bound sees them, with and without the photo's
surroundings.

    python benchmarks/crop_background_picture.py WORKSPACE OUT.png     # a workspace evaluate has run in

Top row: the known crops of the first test photos taken within 45° of the front (`bench_front_back.end_seen`), as
they are (the ground shadow, the studio's grey); bottom row: the same crops white outside segment's mask
(``evaluate.crop_background=white``). Each is captioned with the upper bound's top-1 error there, in degrees (the
bound is in the object frame: no alignment). A benchmark picture: it reads the hidden truth.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from benchmarks.bench_front_back import end_seen
from meshpose.backends.crop import whitened_crops
from meshpose.inference.predictor import PoseEstimator
from meshpose.metrics import rotation_errors_deg
from meshpose.viz import draw_caption
from stages.base import Workspace
from stages.catalog.test_split import test_set

SCALE = 2  # each 128-px crop drawn at 256 px


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("workspace", type=Path)
    ap.add_argument("out")
    ap.add_argument("--photos", type=int, default=5, help="front photos shown")
    ap.add_argument("--category", default="car")
    args = ap.parse_args()
    tests = test_set(Workspace(args.workspace), args.category)
    estimator = PoseEstimator.load(args.workspace / "artifacts" / "upper_bound")
    fronts = [i for i, R in enumerate(tests.rotations) if end_seen(R) == "front"][:args.photos]
    if not fronts:
        raise SystemExit(f"{args.workspace}: no test photo within 45° of the front")
    crops = tests.known_crops(estimator.camera)[fronts]
    all_masks = tests.known_masks(estimator.camera)
    masks = [all_masks[i] for i in fronts]
    white = whitened_crops(crops, masks)
    rows = []
    for label, images in (("as is", crops), ("white", white)):
        hyps = estimator.estimate_crops(images, masks=masks)
        errors = rotation_errors_deg(np.stack([h[0].rotation for h in hyps]), tests.rotations[fronts])
        tiles = [draw_caption(cv2.resize(im, None, fx=SCALE, fy=SCALE, interpolation=cv2.INTER_LINEAR),
                              f"{label}: {e:.0f} deg") for im, e in zip(images, errors, strict=True)]
        rows.append(np.concatenate(tiles, 1))
        print(f"{label}: upper bound's top-1 errors {np.round(errors).astype(int).tolist()} deg")
    cv2.imwrite(args.out, cv2.cvtColor(np.concatenate(rows, 0), cv2.COLOR_RGB2BGR))
    print(f"{args.out}: {len(fronts)} front photos, as they are (top) and white outside segment's mask (bottom)")


if __name__ == "__main__":
    main()

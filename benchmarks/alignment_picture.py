"""The README's "Aligning to your frame" picture: one cluttered photo annotated by hand gives the alignment, and
the aligned model then predicts other cluttered photos in the object frame.

    python benchmarks/alignment_picture.py --model artifacts/merge docs/ [--world hard|clean] [--background white]

Photos: one car (a procedural car, seed 7, with the chosen world's instance augmentation) photographed by
``meshpose.synth.world.photograph`` at known poses, on clutter by default; the object's box is given, as a user
would draw it. The README's picture: ``--world clean`` with a ``--preset clean --set train.background_aug=0.5``
model. Panel 1: the annotated photo with the user's pose, drawn through the alignment (``PoseEstimator.align``).
Panels 2–4: other photos predicted with that alignment, captioned with the truth and the error. Writes
``aligned_prediction.png`` into the folder and prints each error.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from meshpose.geometry.pose import geodesic_distance, pascal_pose_to_rotmat
from meshpose.inference.predictor import PoseEstimator
from meshpose.synth import SceneCamera, make_shape
from meshpose.synth.world import WorldSettings, photograph, prior_shape, split_instances
from pipeline.inspection import contact_sheet

ANNOTATED = (60.0, 15.0, 0.0)
OTHERS = ((150.0, 20.0, 0.0), (240.0, 10.0, 0.0), (330.0, 25.0, 0.0))


def _photo(shape, pose_deg, seed: int, others, background: str, world: WorldSettings
           ) -> tuple[np.ndarray, tuple[float, float, float, float]]:
    camera = SceneCamera(image_size=256, focal_px=480.0, distance=3.0, principal_jitter=0.0)
    image, mask, _ = photograph(shape, np.radians(pose_deg), camera, background, np.random.default_rng(seed),
                                np.array([128.0, 128.0]), world, others)
    rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
    return image, (float(cols[0]), float(rows[0]), float(cols[-1] + 1), float(rows[-1] + 1))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--model", type=Path, default=Path("artifacts/merge"))
    ap.add_argument("--background", choices=["clutter", "white"], default="clutter")
    ap.add_argument("--world", choices=["hard", "clean"], default="hard", help="the photos' world (docs/WORLD.md)")
    args = ap.parse_args()
    estimator = PoseEstimator.load(args.model)
    world = WorldSettings() if args.world == "hard" else WorldSettings.clean()
    car = split_instances([make_shape("car", 7)], 1, "car", world, (0, 2))[0]
    clutter = [prior_shape("car", k, world) for k in range(3)]
    image, box = _photo(car, ANNOTATED, 0, clutter, args.background, world)
    result = estimator.align(image, *ANNOTATED, box=box)
    panels = [estimator.overlay(result.prediction.image, result.aligned, result.prediction.crop,
                                label=f"annotated: az {ANNOTATED[0]:.0f} el {ANNOTATED[1]:.0f}")]
    for k, pose in enumerate(OTHERS, start=1):
        image, box = _photo(car, pose, k, clutter, args.background, world)
        pred = estimator.estimate(image, box=box, top_k=1, alignment=result.A)
        best = pred.hypotheses[0]
        error = np.degrees(geodesic_distance(best.rotation, pascal_pose_to_rotmat(*np.radians(pose))))
        print(f"true az {pose[0]:.0f} el {pose[1]:.0f}: predicted az {np.degrees(best.azimuth):.0f} "
              f"el {np.degrees(best.elevation):.0f}, error {error:.1f} deg")
        panels.append(estimator.overlay(pred.image, best, pred.crop,
                                        label=f"true az {pose[0]:.0f}: error {error:.0f} deg"))
    from PIL import Image

    sheet = contact_sheet(np.stack(panels), ["1 annotated photo → alignment"] + ["aligned prediction"] * 3,
                          cols=4, thumb=256)
    args.out.mkdir(parents=True, exist_ok=True)
    Image.fromarray(sheet).save(args.out / "aligned_prediction.png", format="PNG")
    print(args.out / "aligned_prediction.png")


if __name__ == "__main__":
    main()

"""How good the model's own masks are on photos segment rejects, and what they give the search (known crops).

    python benchmarks/feature_mask_quality.py WS:SEED [WS:SEED ...] [--sure 0.9 0.97 ...] [--set KEY=VALUE ...]

WS: a default run's workspace whose evaluation photos are cluttered (``prepare.test_background=clutter``; so
segment rejected them and kept no mask) and whose merge model carries a foreground head
(``foreground_head.npz``, ``train.foreground_head_steps``); SEED: its ``base.seed``. ``--set`` gives the
workspace's other overrides (``prepare.eval_split=validation`` for a validation workspace): the photos' true
masks are not stored, so the script runs prepare again into a scratch folder with those settings and keeps the
masks the world's renderer returns (the photos are checked to be the same bytes). For each ``--sure`` (the GrabCut
seeding threshold of ``meshpose.inference.feature_mask.mask_from_probabilities``), then the head's cells alone
(``head 0.5``: the cells above 0.5, the centre piece) and the true masks (``truth``: the ceiling of any segmenter),
it prints the masks' mean IoU with the truth and zero-annotation Acc30 averaged over every aligner with those
masks in the search (the default preset's evaluate settings), and under the seed's aligner. Reads the ground truth
to score, as evaluate does.
"""

from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import cv2  # noqa: E402
import numpy as np  # noqa: E402


def true_masks(ws_root: Path, seed: int, sets: list[str]) -> np.ndarray:
    """(N, H, W) bool masks of the workspace's evaluation photos, rendered again by prepare with the same settings."""
    import meshpose.synth.world as world
    from pipeline.params import resolve_params
    from stages.base import Workspace
    from stages.prepare import run as prepare

    masks, photograph = [], world.photograph

    def keeping_masks(*args, **kwargs):
        image, mask, covered = photograph(*args, **kwargs)
        masks.append(mask)
        return image, mask, covered

    params = resolve_params("default", [f"base.seed={seed}", *sets])
    world.photograph = keeping_masks
    try:
        with tempfile.TemporaryDirectory() as scratch:
            prepare(params, Workspace(Path(scratch)))
            again = sorted((Path(scratch) / "artifacts" / "prepare" / "images").glob("test_*.png"))
            for path in again:
                if path.read_bytes() != (ws_root / "artifacts" / "prepare" / "images" / path.name).read_bytes():
                    raise SystemExit(f"{path.name}: prepare with these --set does not give {ws_root}'s photos")
    finally:
        world.photograph = photograph
    return np.stack(masks[params["prepare"]["num_train"]:])


def main() -> None:
    from meshpose.backends.crop import centred_transform, warp_mask
    from meshpose.inference.feature_mask import centre_component, mask_from_probabilities
    from meshpose.inference.model import load_category_model
    from meshpose.inference.predictor import PoseEstimator, SearchSettings
    from pipeline.params import resolve_params
    from stages.base import Workspace
    from stages.catalog.models import model_folder
    from stages.catalog.test_split import test_set
    from stages.evaluate import Config, zero_annotation

    ap = argparse.ArgumentParser()
    ap.add_argument("workspaces", nargs="+", help="WS:SEED")
    ap.add_argument("--sure", type=float, nargs="+", default=[0.9, 0.97])
    ap.add_argument("--set", action="append", default=[], dest="sets")
    args = ap.parse_args()
    table: dict[str, list[tuple[float, float, float]]] = {}
    for spec in args.workspaces:
        root, seed = Path(spec.rsplit(":", 1)[0]), int(spec.rsplit(":", 1)[1])
        params = resolve_params("default", [f"base.seed={seed}", *args.sets])
        search = SearchSettings.from_section(Config.from_params(params).model_dump())
        tests = test_set(Workspace(root), params["base"]["category"])
        model = load_category_model(model_folder(Workspace(root), "merge"))
        if model.foreground_head is None:
            raise SystemExit(f"{root}: the merge model has no foreground_head.npz")
        S = model.camera.image_size
        crops = tests.known_crops(model.camera)
        truth = [warp_mask(m, centred_transform(t.known.centre, t.known.crop_scale(model.camera), S), S)
                 for m, t in zip(true_masks(root, seed, args.sets), tests.images, strict=True)]
        maps = model.feature_maps(crops)
        cells = [model.foreground_head.probabilities(f) for f in maps]
        rules = {f"GrabCut, sure {s}": [mask_from_probabilities(p, c, sure=s)
                                        for p, c in zip(cells, crops, strict=True)] for s in args.sure}
        rules["head 0.5 (no GrabCut)"] = [centre_component(cv2.resize(p, (S, S)) > 0.5) for p in cells]
        rules["truth"] = truth
        estimator = PoseEstimator(model, search)
        for name, masks in rules.items():
            iou = np.mean([0.0 if m is None else (m & t).sum() / max((m | t).sum(), 1)
                           for m, t in zip(masks, truth, strict=True)])
            metrics, _, _ = zero_annotation(tests, estimator.estimate_maps(maps, masks=masks), seed)
            row = (float(iou), metrics.acc30_mean_over_aligners, metrics.acc30_seed_aligned)
            table.setdefault(name, []).append(row)
            print(f"{root.name} seed {seed} | {name}: IoU {row[0]:.3f}, ZA over aligners {row[1]:.3f}, "
                  f"seed's aligner {row[2]:.3f}", flush=True)
    print("\n| masks | mean IoU | ZA Acc30 over aligners | seed's aligner |\n|---|---|---|---|")
    for name, rows in table.items():
        r = np.array(rows)
        per = " / ".join(f"{v:.3f}" for v in r[:, 1])
        print(f"| {name} | {r[:, 0].mean():.3f} | {r[:, 1].mean():.3f} ({per}) | {r[:, 2].mean():.3f} |")


if __name__ == "__main__":
    main()

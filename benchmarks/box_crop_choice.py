"""How the crop kept among a box's crops moves zero-annotation accuracy from box crops (what `pipeline predict` sees).

    python benchmarks/box_crop_choice.py WS:SEED [WS:SEED ...] [--cache DIR] [--set evaluate.KEY=VALUE ...]

WS: a default run's workspace (its `artifacts/merge` model, segment's boxes and masks of its evaluation photos);
SEED: its `base.seed`. For every evaluation photo each crop of the predictor's grid — every fit of `FIT_SEARCH`
with every (du, dv) pair of `box_centre_shifts_px` (11 × 5 × 5 = 275) — is searched once as `PoseEstimator.estimate`
searches its crops (not refined), and its best hypothesis kept (cached in DIR as `<workspace name>.npz`). Then each
rule chooses one crop per photo from the same hypotheses:

- `best`: the predictor's `box_crop_choice='best'` (the fit search's highest score, then the centre search's at
  that fit; a shifted crop wins only by scoring higher);
- `highest`: the highest score of all 275 crops;
- `consensus T r`: `meshpose.inference.crop_consensus.consensus_choice` over all 275 with temperature T and radius r°
  (`box_crop_choice='consensus'`);
- `consensus ... shifts S`: the default T and r over the crops whose shifts are all in S only (`--subsets`: 0 and
  ± 6, ± 3, or 0 alone by default) — what the predictor
  searches and votes over with `box_centre_shifts_px=S` (each crop is searched on its own, so the cached subset is
  exactly that run's): fewer crops, less time (`benchmarks/predict_centre_search_timing.py` times them).

Printed per rule: zero-annotation Acc30 averaged over every aligner (one-image alignment about up, evaluate's
default) per workspace and their mean, and under the least-squares alignment Acc30, Acc10 and the median error
(a diagnostic). Reads the evaluation photos' ground truth to score them, nothing else. `--set` overrides the default
preset's settings before the crops are searched (another `evaluate.box_centre_shifts_px` grid, say); a cache holds
one grid's hypotheses, so give each setting its own DIR.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402

from meshpose.backends.crop import CropTransform  # noqa: E402
from meshpose.inference.crop_consensus import consensus_choice  # noqa: E402
from meshpose.inference.locate import FIT_SEARCH  # noqa: E402
from meshpose.inference.model import load_category_model  # noqa: E402
from meshpose.inference.predictor import PoseEstimator, SearchSettings  # noqa: E402
from meshpose.metrics import acc30_over_aligners, oracle_alignment, rotation_errors_deg  # noqa: E402
from pipeline.params import resolve_params  # noqa: E402
from stages.base import Workspace  # noqa: E402
from stages.catalog.models import model_folder  # noqa: E402
from stages.catalog.test_split import test_set  # noqa: E402

RULES = [("best", None), ("highest", None)] + [("consensus", (t, r)) for t in (0.05, 0.1, 0.2) for r in (10, 15, 20)]
DEFAULT = SearchSettings()


def shift_subset(magnitudes: str) -> tuple[float, ...]:
    """'M,M,...' (pixels) → the centre shifts 0 and ± each M, sorted."""
    return tuple(sorted({0.0} | {sign * float(m) for m in magnitudes.split(",") for sign in (-1, 1)}))


def crop_grid_hypotheses(ws: Workspace, seed: int, overrides: list[str] = ()) -> dict[str, np.ndarray]:
    """Every evaluation photo's crops searched: ``CR`` (N, C, 3, 3, 3) top-3 rotations, ``Cs`` (N, C, 3) their
    scores (−inf where missing), ``tries`` (C, 3) (fit, du, dv), ``Rgt`` (N, 3, 3), ``ok`` (N,) segmented."""
    params = resolve_params("default", [f"base.seed={seed}", *overrides])
    tests = test_set(ws, params["base"]["category"])
    estimator = PoseEstimator(load_category_model(model_folder(ws, "merge")),
                              SearchSettings.from_section(params["evaluate"]))
    shifts = estimator.search.box_centre_shifts_px
    tries = [(f, (du, dv)) for f in FIT_SEARCH for du in shifts for dv in shifts]
    CR = np.full((len(tests), len(tries), 3, 3, 3), np.nan)
    Cs = np.full((len(tests), len(tries), 3), -np.inf)
    ok = np.zeros(len(tests), bool)
    started = time.time()
    for i, t in enumerate(tests.images):
        if not t.segmented:
            continue
        ok[i] = True
        image = t.load()
        mask = t.segment_mask(CropTransform(1.0, 0.0, 0.0), image.shape[:2])
        _, per_crop = estimator.searched_crops(image, tuple(t.segment.box), mask, tries, 3, refine=False)
        for j, hyps in enumerate(per_crop):
            for k, h in enumerate(hyps[:3]):
                CR[i, j, k], Cs[i, j, k] = h.rotation, h.score
        print(f"{ws.root.name}: photo {i + 1}/{len(tests)} ({time.time() - started:.0f} s)", flush=True)
    return {"CR": CR, "Cs": Cs, "tries": np.array([[f, du, dv] for f, (du, dv) in tries]),
            "Rgt": tests.rotations, "ok": ok}


def chosen_rotations(d: dict[str, np.ndarray], rule: str, arg) -> np.ndarray:
    """(N, 3, 3) each photo's kept top-1 under ``rule`` (NaN where segment rejected the photo)."""
    tries, scores, rotations = d["tries"], d["Cs"][:, :, 0], d["CR"][:, :, 0]
    unshifted = np.flatnonzero((tries[:, 1] == 0) & (tries[:, 2] == 0))
    out = np.full((len(scores), 3, 3), np.nan)
    for i in np.flatnonzero(d["ok"]):
        if rule == "best":
            first = unshifted[np.argmax(scores[i, unshifted])]
            same_fit = np.flatnonzero(np.isclose(tries[:, 0], tries[first, 0]))
            shifted = same_fit[np.argmax(scores[i, same_fit])]
            pick = shifted if scores[i, shifted] > scores[i, first] else first
        elif rule == "highest":
            pick = int(np.argmax(scores[i]))
        else:
            among = np.arange(len(tries)) if len(arg) == 2 else \
                np.flatnonzero(np.isin(tries[:, 1], arg[2]) & np.isin(tries[:, 2], arg[2]))
            pick = among[consensus_choice(rotations[i, among], scores[i, among], *arg[:2])]
        out[i] = rotations[i, pick]
    return out


def scored(d: dict[str, np.ndarray], R: np.ndarray) -> tuple[float, float, float, float]:
    """(Acc30 over aligners, least-squares-aligned Acc30, Acc10, median °); a rejected photo counts 180°."""
    R_gt = d["Rgt"]
    over = acc30_over_aligners(R, R_gt, "yaw")[0]
    found = np.isfinite(R).all(axis=(1, 2))
    errors = np.full(len(R), 180.0)
    errors[found] = rotation_errors_deg(R[found] @ oracle_alignment(R[found], R_gt[found]), R_gt[found])
    return over, float(np.mean(errors < 30)), float(np.mean(errors < 10)), float(np.median(errors))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("runs", nargs="+", metavar="WS:SEED")
    ap.add_argument("--cache", type=Path, default=Path("box_crop_choice_cache"))
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="a setting of the default preset changed before searching (repeatable)")
    ap.add_argument("--subsets", nargs="*", default=["6", "3", "0"], metavar="M,M,...",
                    help="consensus rows over the crops whose shifts are 0 and ± these pixels only (those the cache "
                         "holds)")
    args = ap.parse_args()
    args.cache.mkdir(parents=True, exist_ok=True)
    data = []
    for run in args.runs:
        path, seed = run.rsplit(":", 1)
        ws = Workspace(Path(path))
        cached = args.cache / f"{ws.root.name}.npz"
        if not cached.exists():
            np.savez(cached, **crop_grid_hypotheses(ws, int(seed), args.overrides))
        data.append(dict(np.load(cached, allow_pickle=False)))
    consensus = (DEFAULT.box_consensus_temperature, DEFAULT.box_consensus_radius_deg)
    cached_shifts = set(np.unique(data[0]["tries"][:, 1]).tolist())
    subsets = [kept for kept in map(shift_subset, args.subsets) if set(kept) <= cached_shifts]
    for rule, arg in RULES + [("consensus", (*consensus, kept)) for kept in subsets]:
        rows = np.array([scored(d, chosen_rotations(d, rule, arg)) for d in data])
        label = rule if arg is None else f"{rule} T={arg[0]} r={arg[1]}" + \
            (f" shifts={list(arg[2])}" if len(arg) == 3 else "")
        print(f"{label:50s} over aligners {' / '.join(f'{x:.3f}' for x in rows[:, 0])} mean {rows[:, 0].mean():.3f}"
              f" | least squares Acc30 {rows[:, 1].mean():.3f} Acc10 {rows[:, 2].mean():.3f} median "
              f"{rows[:, 3].mean():.1f}", flush=True)


if __name__ == "__main__":
    main()

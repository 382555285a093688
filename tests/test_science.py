"""Tests that guard the science at smoke size (seeded, deterministic, seconds): the method learns — far above
chance, and so does its upper bound; the fast pose search finds what the NeMo-style reference finds; orbit
calibration is what makes a world of tilted input cameras learnable. They fail when nothing learns.

Chance is the best constant prediction on the same test images (every test rotation tried as the answer for all
of them): 0.31 Acc30 on the smoke chain's 16. Measured on these runs (seeded, deterministic for one set of library
versions; 2026-12-21, OpenCV 5.1.0 / 4.14.0): the smoke model's zero-annotation frame aligns 0.62 / 0.50 of them
within 30° (least-squares alignment; 0.75 with the libraries of 2026-12-18), its upper bound 0.81; in the tilted
world calibration on/off gives 0.48 / 0.17 and 0.52 / 0.17 over two training seeds."""

from __future__ import annotations

import json

import numpy as np
import pytest

from meshpose.geometry.pose import geodesic_distance
from meshpose.metrics import oracle_alignment, rotation_errors_deg
from pipeline.params import resolve_params
from stages.base import STAGE_NAMES, Workspace
from stages.catalog import test_split
from stages.registry import stage_module

# smoke: 4 training instances × 24 views at 64 px, 4 epochs, 16 test images (tests/conftest.py's chain)
# Above the best constant prediction, in Acc30. The smoke model's zero-annotation margin moves with the libraries'
# resampling numerics (measured +0.44 on 2026-12-18; +0.31 with OpenCV 5.1.0 and +0.19 with 4.14.0 and 5.0.0 on
# 2026-12-21, numpy 2.4.6, pillow 13.0.0), its upper bound's does not (+0.50 in every one of them).
ZA_MARGIN = 0.15
UB_MARGIN = 0.3
# two training seeds, 6 epochs and 24 test images: with one seed, 3 epochs and 12 images the calibration's gain
# ranged from +0.42 to +0.08 across those library versions
TILTED_TRAIN_SEEDS = (0, 1)


def chance_acc30(R_gt: np.ndarray) -> float:
    """Acc30 of the best constant prediction: every test rotation tried as the answer for all images."""
    return max(float(np.mean(np.degrees(geodesic_distance(R, R_gt)) < 30)) for R in R_gt)


def _metrics(root) -> dict:
    return json.loads((root / "artifacts" / "metrics.json").read_text())


def _top1(root, protocol: str) -> np.ndarray:
    from schemas.evaluate import PredictionRow
    from schemas.parquet import read_rows

    rows = [r for r in read_rows(root / "artifacts/evaluate/predictions.parquet", PredictionRow)
            if r.protocol == protocol and r.rank == 0]
    return {r.image_id: np.reshape(r.rotation, (3, 3)) for r in rows}


def test_the_smoke_model_and_its_upper_bound_beat_chance_by_a_wide_margin(smoke_chain):
    tests = test_split.test_set(smoke_chain.ws, "car")
    chance = chance_acc30(tests.rotations)
    m = _metrics(smoke_chain.root)
    za, ub = m["zero_annotation"], m["upper_bound"]
    # the learned frame is consistent: one rotation aligns most test predictions (frame-free measure)
    assert za["acc30_oracle_alignment"] >= chance + ZA_MARGIN, (za, chance)
    assert ub["acc30"] >= chance + UB_MARGIN, (ub, chance)
    assert za["median_deg"] < 45.0 and ub["median_deg"] < 45.0


def test_the_fast_search_finds_what_the_reference_finds(smoke_chain):
    from meshpose.inference.model import load_category_model
    from meshpose.inference.predictor import PoseEstimator, SearchSettings

    search = SearchSettings.from_section(smoke_chain.params["evaluate"])
    model = load_category_model(smoke_chain.ws.stage_dir("merge"))
    tests = test_split.test_set(smoke_chain.ws, "car", 10)
    crops = tests.known_crops(model.camera)
    fast = [h[0].rotation for h in PoseEstimator(model, search).estimate_crops(crops)]
    reference = [h[0].rotation for h in PoseEstimator(model, search.model_copy(
        update={"mode": "reference", "reference_steps": 100})).estimate_crops(crops)]
    fast, reference = np.stack(fast), np.stack(reference)
    agree = np.degrees(geodesic_distance(fast, reference))
    assert np.mean(agree < 20.0) >= 0.8, agree.round(1)
    R_gt = tests.rotations
    acc = [np.mean(rotation_errors_deg(R @ oracle_alignment(R, R_gt), R_gt) < 30) for R in (fast, reference)]
    assert abs(acc[0] - acc[1]) <= 0.2, acc


@pytest.fixture(scope="module")
def tilted(tmp_path_factory):
    """Training photos from high input cameras (elevation 25–40°): the paper's P_y = I poses are far off."""
    sets = ["prepare.elevation_deg=[25.0, 40.0]", "prepare.num_test=24", "train.epochs=6",
            "evaluate.protocols=[zero_annotation]", "evaluate.overlays=0"]
    root = tmp_path_factory.mktemp("tilted")
    ws = Workspace(root)
    params = resolve_params("smoke", sets)
    for name in STAGE_NAMES[:STAGE_NAMES.index("superres") + 1]:
        stage_module(name).run(params, ws)
    out = {True: [], False: []}
    for calibration in (True, False):
        for seed in TILTED_TRAIN_SEEDS:
            p = resolve_params("smoke", sets + [f"train.orbit_calibration={str(calibration).lower()}",
                                                f"train.seed={seed}"])
            for name in ("train", "merge", "evaluate"):
                stage_module(name).run(p, ws)
            out[calibration].append(_metrics(root)["zero_annotation"])
    return out


def test_orbit_calibration_separates_a_tilted_world(tilted):
    on, off = ({key: float(np.mean([m[key] for m in tilted[c]])) for key in ("acc30_oracle_alignment", "median_deg")}
               for c in (True, False))
    # measured +0.31 (OpenCV 5.1.0) and +0.35 (4.14.0), medians 39° / 31° against 63°
    assert on["acc30_oracle_alignment"] >= off["acc30_oracle_alignment"] + 0.2, (on, off)
    assert on["median_deg"] < off["median_deg"]

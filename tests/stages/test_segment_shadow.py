"""segment.remove_shadow reaches the threshold segmenter: on rendered studio photos (cast shadows) the masks lose
the shadow; switched off, every non-white pixel is object again."""

from __future__ import annotations

import json
import shutil

import numpy as np

from pipeline.params import resolve_params
from schemas.npz import read_npz
from schemas.parquet import read_rows
from schemas.segment import CROP_NPZ, SegmentRow
from stages.base import Workspace
from stages.registry import stage_module


def _segment_areas(ws: Workspace) -> dict[str, float]:
    """image id → mask pixels in original-photo pixels (crop area / crop scale²)."""
    areas = {}
    for row in read_rows(ws.stage_dir("segment") / "segments.parquet", SegmentRow):
        if row.status == "ok":
            mask = read_npz(ws.resolve(row.crop_path), CROP_NPZ)["mask"]
            areas[row.image_id] = float(mask.sum()) / row.crop_scale ** 2
    return areas


def test_remove_shadow_shrinks_the_masks_of_shadowed_photos_and_can_be_switched_off(tmp_path):
    sets = ["prepare.photo=rendered", "prepare.num_train=2", "prepare.num_test=6", "prepare.image_size=256"]
    first = Workspace(tmp_path / "on")
    stage_module("prepare").run(resolve_params("smoke", sets=sets), first)
    shutil.copytree(first.root, tmp_path / "off")
    second = Workspace(tmp_path / "off")
    stage_module("segment").run(resolve_params("smoke", sets=sets), first)
    stage_module("segment").run(resolve_params("smoke", sets=[*sets, "segment.remove_shadow=false"]), second)
    with_removal, without = _segment_areas(first), _segment_areas(second)
    assert with_removal.keys() == without.keys() and len(with_removal) == 8
    ratios = np.array([with_removal[k] / without[k] for k in with_removal])
    assert np.all(ratios < 1.0) and np.mean(ratios) < 0.85
    manifest = json.loads((second.stage_dir("segment") / "manifest.json").read_text())
    assert manifest["config"]["segment"]["remove_shadow"] is False

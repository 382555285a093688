"""Stage `prepare` on the synthetic world: the evaluation split it makes and how many images it holds."""

import pyarrow.parquet as pq

from stages.base import Workspace
from stages.prepare import run

TINY = {"num_train": 1, "num_test": 2, "num_validation": 3, "image_size": 64}


def prepared(tmp_path, split: str):
    ws = Workspace(tmp_path / split)
    manifest = run({"base": {"category": "car", "seed": 0}, "prepare": {**TINY, "eval_split": split}}, ws)
    rows = pq.read_table(ws.hidden_dir("prepare") / "instances.parquet").to_pylist()
    return manifest, {r["image_id"]: r["shape_id"] for r in rows}


def test_the_validation_split_has_its_own_size_and_shapes(tmp_path):
    test_manifest, test_shapes = prepared(tmp_path, "test")
    val_manifest, val_shapes = prepared(tmp_path, "validation")
    held_out = lambda shapes: sorted(s for i, s in shapes.items() if i.startswith("test_"))  # noqa: E731
    assert held_out(test_shapes) == ["test_shape_0000", "test_shape_0001"]
    assert held_out(val_shapes) == ["validation_shape_0000", "validation_shape_0001", "validation_shape_0002"]
    assert test_manifest.counts["test_images"] == 2 and val_manifest.counts["test_images"] == 3
    assert test_shapes["train_00000"] == val_shapes["train_00000"]  # the training images do not depend on it

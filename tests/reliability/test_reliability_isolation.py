"""Hidden ground truth, isolated at the OS level: each stage runs in a process of its own on a copy of the workspace
from which the truth it must not see is gone, and writes byte for byte what it writes with everything there.

- train and merge (orbit calibration on and off; both merge strategies): no artifacts/prepare/hidden and no
  artifacts/generate/hidden at all.
- evaluate: a hidden folder holding only the test images' poses and cameras (no training truth, no shapes).
- few_shot: only the k annotated training images' poses and the test images' (no other truth, no shapes).
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from reliability_helpers import run_stages, subprocess_env, visible_files, write_workspace_params

from schemas.parquet import read_rows, write_rows
from schemas.prepare import GtPoseRow, HiddenInstanceRow, ImageRow

TINY = ["prepare.num_train=3", "prepare.num_test=3", "prepare.image_size=96", "generate.num_views=8",
        "train.epochs=1", "merge.finetune_epochs=1", "evaluate.refine_steps=2", "evaluate.overlays=1",
        "few_shot.k=2", "few_shot.epochs=1"]


@pytest.fixture(scope="module")
def upstream(tmp_path_factory):
    """A workspace run up to superres (the emulator read the truth to make the views, as it may)."""
    root = tmp_path_factory.mktemp("upstream")
    params = write_workspace_params(root, *TINY)
    run_stages(params, root, "prepare", "segment", "generate", "superres")
    return root


def _copy(src: Path, dst: Path, sets: list[str]) -> tuple[Path, dict]:
    shutil.copytree(src, dst)
    return dst, write_workspace_params(dst, *TINY, *sets)


ISOLATED_RUN = """
import json, shutil, sys
from pathlib import Path
from pipeline.params import load_params, resolve_params, write_params
from stages.base import Workspace
from stages.registry import stage_module
for root, what, *extra in json.loads(sys.argv[1]):
    root = Path(root)
    if what == "copy-of":                 # the workspace as another job left it
        shutil.copytree(extra[0], root)
    elif what == "params":                # this copy's params (the merge strategy)
        sets = json.loads(extra[0])
        write_params(root / "params.yaml", resolve_params("smoke", sets), "smoke", sets)
    else:
        stage_module(what).run(load_params(root / "params.yaml"), Workspace(root))
"""


def _run_isolated(*jobs) -> None:
    """Run (workspace, stage) jobs — and the copies and params edits they need — in order in one other process
    (one torch import for all of them)."""
    done = subprocess.run([sys.executable, "-c", ISOLATED_RUN, json.dumps([[str(x) for x in job] for job in jobs])],
                          env=subprocess_env(), capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout + done.stderr


def _same_outputs(a: Path, b: Path, stage: str) -> None:
    files = visible_files(a / "artifacts" / stage)
    assert files and files == visible_files(b / "artifacts" / stage)
    different = [str(f) for f in files if (a / "artifacts" / stage / f).read_bytes()
                 != (b / "artifacts" / stage / f).read_bytes()]
    assert different == [], f"{stage}: outputs differ without the hidden truth"


def _remove_truth(root: Path) -> None:
    for stage in ("prepare", "generate"):
        shutil.rmtree(root / "artifacts" / stage / "hidden", ignore_errors=True)
    assert not any((root / "artifacts").rglob("hidden"))


def _keep_truth_of(root: Path, image_ids) -> None:
    """prepare's hidden folder reduced to the poses and cameras of ``image_ids``; no shapes."""
    hidden = root / "artifacts" / "prepare" / "hidden"
    keep = set(image_ids)
    for name, model in (("gt_poses.parquet", GtPoseRow), ("instances.parquet", HiddenInstanceRow)):
        write_rows(hidden / name, [r for r in read_rows(hidden / name, model) if r.image_id in keep], model)
    shutil.rmtree(hidden / "shapes")
    shutil.rmtree(root / "artifacts" / "generate" / "hidden", ignore_errors=True)


def test_train_and_merge_write_the_same_without_any_hidden_truth(upstream, tmp_path):
    """Per calibration setting: train once, then merge with each strategy (a copy of the trained workspace each),
    normally here and without the truth in one other process."""
    jobs, pairs = [], []
    for calibration in ("true", "false"):
        sets = [f"train.orbit_calibration={calibration}"]
        normal, params = _copy(upstream, tmp_path / f"normal-{calibration}", sets)
        isolated, _ = _copy(upstream, tmp_path / f"isolated-{calibration}", sets)
        _remove_truth(isolated)
        run_stages(params, normal, "train")
        jobs.append((isolated, "train"))
        for strategy in ("faithful", "robust"):
            n, i = normal.with_name(f"{normal.name}-{strategy}"), isolated.with_name(f"{isolated.name}-{strategy}")
            shutil.copytree(normal, n)
            merge_sets = [*TINY, *sets, f"merge.strategy={strategy}"]
            run_stages(write_workspace_params(n, *merge_sets), n, "merge")
            jobs += [(i, "copy-of", isolated), (i, "params", json.dumps(merge_sets)), (i, "merge")]
            pairs.append((normal, isolated, n, i))
    _run_isolated(*jobs)
    for normal, isolated, n, i in pairs:
        _same_outputs(normal, isolated, "train")
        _same_outputs(n, i, "merge")


def test_evaluate_needs_only_the_test_images_truth(upstream, tmp_path):
    normal, params = _copy(upstream, tmp_path / "normal", [])
    run_stages(params, normal, "train", "merge", "upper_bound", "evaluate")
    isolated = tmp_path / "isolated"
    shutil.copytree(normal, isolated)
    shutil.rmtree(isolated / "artifacts" / "evaluate")
    tests = [r.image_id for r in read_rows(normal / "artifacts/prepare/images.parquet", ImageRow) if r.split == "test"]
    _keep_truth_of(isolated, tests)
    _run_isolated((isolated, "evaluate"))
    _same_outputs(normal, isolated, "evaluate")
    assert (normal / "artifacts/metrics.json").read_bytes() == (isolated / "artifacts/metrics.json").read_bytes()


def test_few_shot_needs_only_its_k_annotations_and_the_test_truth(upstream, tmp_path):
    normal, params = _copy(upstream, tmp_path / "normal", [])
    run_stages(params, normal, "few_shot")
    isolated, _ = _copy(upstream, tmp_path / "isolated", [])
    rows = read_rows(upstream / "artifacts/prepare/images.parquet", ImageRow)
    annotated = sorted(r.image_id for r in rows if r.split == "train")[:2]
    _keep_truth_of(isolated, annotated + [r.image_id for r in rows if r.split == "test"])
    _run_isolated((isolated, "few_shot"))
    _same_outputs(normal, isolated, "few_shot")

"""Atomic artifacts and per-object resume (issue: "a stage killed (SIGKILL) mid-run and run again resumes per
object (finished objects are not recomputed) and ends with outputs equal to an uninterrupted run's. A half-written
file is never read as valid").

`generate` runs on 8 objects in a fresh interpreter, is SIGKILLed from outside after a few objects, SIGKILLs
itself in the middle of writing an NPZ on the second try, and finishes on the third (plain `python -m pipeline
stage generate`); the result must equal an uninterrupted run's in a copy of the workspace.
"""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from reliability_helpers import (
    assert_npz_equal,
    assert_parquet_equal,
    identity,
    pipeline_cli,
    run_stages,
    subprocess_env,
    visible_files,
    write_workspace_params,
)

from schemas.io import file_sha256

N_OBJECTS = 8
SETS = (f"prepare.num_train={N_OBJECTS}", "prepare.num_test=0")

SLOW_CHILD = """
import sys, time
import stages.generate as generate
real = generate.write_npz
def slow_write(*args, **kwargs):  # each object takes >= 0.3 s: the parent's SIGKILL lands mid-run
    time.sleep(0.15)
    real(*args, **kwargs)
    time.sleep(0.15)
generate.write_npz = slow_write
from pipeline.cli import app
app(["stage", "generate", "-w", sys.argv[1]], prog_name="pipeline")
"""

DYING_CHILD = """
import os, signal, sys
import numpy as np
real = np.savez_compressed
calls = []
def dying_savez(file, **arrays):  # the 2nd NPZ of this run: write it, cut it in half, then SIGKILL
    calls.append(1)
    real(file, **arrays)
    if len(calls) == 2:
        file.flush()
        file.truncate(file.tell() // 2)
        file.flush()
        os.fsync(file.fileno())
        os.kill(os.getpid(), signal.SIGKILL)
np.savez_compressed = dying_savez
from pipeline.cli import app
app(["stage", "generate", "-w", sys.argv[1]], prog_name="pipeline")
"""


@pytest.fixture(scope="module")
def workspaces(tmp_path_factory):
    """(a workspace with prepare + segment done, a copy of it where generate ran uninterrupted)."""
    base = tmp_path_factory.mktemp("resume")
    ws = base / "ws"
    params = write_workspace_params(ws, *SETS)
    run_stages(params, ws, "prepare", "segment")
    reference = base / "reference"
    shutil.copytree(ws, reference)
    run_stages(params, reference, "generate")
    return ws, reference


def _finished(views: Path) -> set[str]:
    """Objects whose done-marker records the sha256 of the NPZ beside it."""
    done = set()
    for marker in views.glob("train_*.npz.done.json"):
        npz = views / marker.name.removesuffix(".done.json")
        if npz.is_file() and json.loads(marker.read_text()).get("sha256") == file_sha256(npz):
            done.add(npz.stem)
    return done


def _object_files(ident: dict, objects: set[str]) -> dict:
    return {k: v for k, v in ident.items() if Path(k).name.split(".")[0] in objects}


def _script(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def _store(ws: Path) -> Path:
    """Where generate computes its view sets and keeps their done-markers (stages.base.map_objects)."""
    return ws / "artifacts" / ".resume" / "generate" / "views"


def test_sigkill_and_resume_recompute_only_unfinished_objects(workspaces, tmp_path):
    ws, reference = workspaces
    views = _store(ws)

    # 1. SIGKILL from outside once three objects are done
    proc = subprocess.Popen([sys.executable, str(_script(tmp_path, "slow.py", SLOW_CHILD)), str(ws)],
                            env=subprocess_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120
    while len(list(views.glob("train_*.npz.done.json"))) < 3:  # (not '*': temp files are '.train_…')
        assert proc.poll() is None, f"generate ended before it could be killed: {proc.stderr.read().decode()}"
        assert time.monotonic() < deadline, "generate made no progress"
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    assert proc.wait(timeout=60) == -signal.SIGKILL
    first = _finished(views)
    assert 3 <= len(first) < N_OBJECTS
    assert not (ws / "artifacts" / "generate" / "views.parquet").exists()
    after_kill = _object_files(identity(views), first)

    # 2. a rerun that dies (SIGKILL) in the middle of writing its second NPZ
    result = subprocess.run([sys.executable, str(_script(tmp_path, "dying.py", DYING_CHILD)), str(ws)],
                            env=subprocess_env(), capture_output=True, text=True, timeout=300)
    assert result.returncode == -signal.SIGKILL, result.stderr
    second = _finished(views)
    assert first < second and len(second) == len(first) + 1, "only one more object may have finished"
    assert _object_files(identity(views), first) == after_kill, "finished objects were recomputed"
    half_written = [p for p in views.iterdir() if p.name.startswith(".") and p.suffix == ".npz"]
    assert half_written and all(p.stat().st_size > 0 for p in half_written), "the kill should leave a temp file"
    from schemas.generate import VIEWS_NPZ
    from schemas.npz import read_npz

    for npz in views.glob("train_*.npz"):  # whatever carries a final name is complete
        read_npz(npz, VIEWS_NPZ)
    after_second = _object_files(identity(views), second)

    # 3. the plain command finishes the job
    result = pipeline_cli("stage", "generate", "-w", str(ws))
    assert result.returncode == 0, result.stdout + result.stderr
    assert _object_files(identity(views), second) == after_second, "finished objects were recomputed"
    assert _finished(views) == {f"train_{i:05d}" for i in range(N_OBJECTS)}
    published = ws / "artifacts" / "generate" / "views"
    assert all((published / f"{name}.npz").samefile(views / f"{name}.npz") for name in _finished(views)), \
        "the stage folder holds the stored view sets (hard links)"

    # outputs equal to the uninterrupted run's, file by file (hidden temp files are .dvcignore'd)
    ours, theirs = ws / "artifacts" / "generate", reference / "artifacts" / "generate"
    assert visible_files(ours) == visible_files(theirs)
    for rel in visible_files(ours):
        if rel.suffix == ".npz":
            assert_npz_equal(ours / rel, theirs / rel)
        elif rel.suffix == ".parquet":
            assert_parquet_equal(ours / rel, theirs / rel)
        assert (ours / rel).read_bytes() == (theirs / rel).read_bytes(), rel


def _truncate(path: Path) -> None:
    data = path.read_bytes()
    with open(path, "r+b") as fh:
        fh.truncate(len(data) // 2)


def _flip_byte(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))


CORRUPTIONS = {
    "truncated_npz": lambda npz, marker: _truncate(npz),
    "flipped_byte_in_npz": lambda npz, marker: _flip_byte(npz),
    "deleted_npz": lambda npz, marker: npz.unlink(),
    "garbage_marker": lambda npz, marker: marker.write_text("{not json"),
    "marker_not_an_object": lambda npz, marker: marker.write_text("[1, 2, 3]"),
    "marker_without_summary": lambda npz, marker: marker.write_text(json.dumps(
        {k: v for k, v in json.loads(marker.read_text()).items() if k != "summary"})),
}


@pytest.mark.parametrize("corruption", sorted(CORRUPTIONS))
def test_a_damaged_output_or_marker_is_recomputed_not_read_as_valid(workspaces, tmp_path, corruption):
    from pipeline.params import load_params

    _, reference = workspaces
    ws = tmp_path / "ws"
    shutil.copytree(reference, ws)
    views = _store(ws)
    victim = views / "train_00003.npz"
    CORRUPTIONS[corruption](victim, victim.with_name(victim.name + ".done.json"))
    before = identity(views)
    run_stages(load_params(ws / "params.yaml"), ws, "generate")
    after = identity(views)
    changed = {k for k in after if before.get(k) != after[k]}
    assert changed == {"train_00003.npz", "train_00003.npz.done.json"}, "exactly the damaged object is redone"
    ref_views = reference / "artifacts" / "generate" / "views"
    assert victim.read_bytes() == (ref_views / victim.name).read_bytes()
    assert (ws / "artifacts" / "generate" / "views" / victim.name).read_bytes() == victim.read_bytes()
    assert_parquet_equal(ws / "artifacts" / "generate" / "views.parquet",
                         reference / "artifacts" / "generate" / "views.parquet")


def test_a_downstream_stage_refuses_a_truncated_input(workspaces, tmp_path):
    from pipeline.params import load_params
    from schemas.parquet import ArtifactError

    _, reference = workspaces
    ws = tmp_path / "ws"
    shutil.copytree(reference, ws)
    _truncate(ws / "artifacts" / "generate" / "views" / "train_00001.npz")
    with pytest.raises(ArtifactError, match=r"train_00001\.npz: not a readable NPZ file"):
        run_stages(load_params(ws / "params.yaml"), ws, "superres")
    assert not (ws / "artifacts" / "superres" / "views.parquet").exists()


# --------------------------------------------------------------------------- map_objects and its inputs
class _Toy:
    """Items 'a', 'b', 'c' computed from ``inputs[item]``; 'bad' inputs are rejected."""

    def __init__(self, root: Path):
        self.root, self.inputs, self.calls = root, {"a": "1", "b": "2", "c": "3"}, []

    def output(self, item: str) -> Path:
        return self.root / "artifacts" / "segment" / f"{item}.txt"

    def compute(self, item: str, path: Path) -> dict:
        from schemas.io import atomic_write_text
        from stages.base import ItemRejected

        self.calls.append(item)
        if self.inputs[item] == "bad":
            raise ItemRejected(f"input of {item} is bad")
        atomic_write_text(path, f"{item}={self.inputs[item]}")
        return {"value": self.inputs[item]}

    def run(self, cfg: str = "cfg", use_inputs: bool = True):
        from stages.base import Workspace, inputs_fingerprint, map_objects

        self.calls = []
        fingerprint = (lambda item: inputs_fingerprint(item, self.inputs[item])) if use_inputs else None
        summaries, _ = map_objects(Workspace(self.root), "segment", ["a", "b", "c"], key=str, output=self.output,
                                   make_compute=lambda: self.compute, cfg_hash=cfg, inputs=fingerprint)
        return summaries


def test_map_objects_skips_finished_items_and_redoes_what_changed(tmp_path):
    toy = _Toy(tmp_path)
    assert toy.run() == {"a": {"value": "1"}, "b": {"value": "2"}, "c": {"value": "3"}}
    assert toy.calls == ["a", "b", "c"]
    assert toy.run() == {"a": {"value": "1"}, "b": {"value": "2"}, "c": {"value": "3"}} and toy.calls == []
    toy.inputs["b"] = "20"  # an upstream input changed: only that item is redone
    assert toy.run()["b"] == {"value": "20"} and toy.calls == ["b"]
    assert toy.output("b").read_text() == "b=20"
    toy.run(cfg="other")  # a config change redoes everything
    assert toy.calls == ["a", "b", "c"]


def test_map_objects_rejections_are_final_until_the_input_changes(tmp_path):
    toy = _Toy(tmp_path)
    toy.run()
    toy.inputs["c"] = "bad"
    assert toy.run()["c"] == {"rejected": "input of c is bad"} and toy.calls == ["c"]
    assert not toy.output("c").exists(), "the output of the earlier, accepted input must not linger"
    assert toy.run()["c"] == {"rejected": "input of c is bad"} and toy.calls == [], "a rejection is a result"
    toy.inputs["c"] = "3"
    assert toy.run()["c"] == {"value": "3"} and toy.calls == ["c"]


def test_map_objects_without_inputs_retries_rejections(tmp_path):
    """Without an inputs fingerprint a changed input cannot be seen, so rejected items are retried each run."""
    toy = _Toy(tmp_path)
    toy.inputs["a"] = "bad"
    toy.run(use_inputs=False)
    toy.run(use_inputs=False)
    assert toy.calls == ["a"]


def test_segment_redoes_crops_whose_prepared_image_changed(tmp_path):
    ws, fresh = tmp_path / "ws", tmp_path / "fresh"
    run_stages(write_workspace_params(ws), ws, "prepare", "segment")
    changed = write_workspace_params(ws, "prepare.elevation_deg=[20, 30]")
    run_stages(changed, ws, "prepare", "segment")
    run_stages(changed, fresh, "prepare", "segment")
    for rel in ("artifacts/segment/crops/train_00000.npz", "artifacts/segment/segments.parquet"):
        assert (ws / rel).read_bytes() == (fresh / rel).read_bytes(), f"{rel} is stale"

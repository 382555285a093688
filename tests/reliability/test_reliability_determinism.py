"""Same seed and params → byte-identical artifacts across processes (CPU, deterministic algorithms on); every
artifact is written atomically (temp file + rename).

Chain A is the session's smoke chain (tests/conftest.py), run in this process under an audit hook that records
every rename: each file a stage leaves under artifacts/ must have arrived by one (a direct write can be seen half
done). Chain B is the same stages in another process. Every file both leave under artifacts/ — tables,
arrays, checkpoints, manifests with their hashes, metrics.json, pictures — must be the same bytes; timings live
only in the run_info.json files, which are left out.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from reliability_helpers import (
    assert_npz_equal,
    assert_parquet_equal,
    subprocess_env,
    visible_files,
)

CHAIN_B = """
import sys
from pathlib import Path
from pipeline.params import resolve_params
from stages.base import STAGE_NAMES, Workspace
from stages.registry import stage_module
params, ws = resolve_params("smoke"), Workspace(Path(sys.argv[1]))
for name in STAGE_NAMES:
    stage_module(name).run(params, ws)
"""


@pytest.fixture(scope="module")
def chains(smoke_chain, tmp_path_factory):
    """Chain A: the session's smoke chain (this process); chain B: the same stages in another process (one
    process for the chain: `pipeline run`'s DVC path, a process per stage, is tested in tests/pipeline)."""
    a, b = smoke_chain.root, tmp_path_factory.mktemp("chain_b")
    done = subprocess.run([sys.executable, "-c", CHAIN_B, str(b)], env=subprocess_env(), capture_output=True,
                          text=True, timeout=600)
    assert done.returncode == 0, done.stdout + done.stderr
    files = visible_files(a / "artifacts")
    assert files == visible_files(b / "artifacts"), "the two runs wrote different sets of files"
    return a / "artifacts", b / "artifacts", files, smoke_chain.renamed


def _of(files, *suffixes):
    return [f for f in files if f.suffix in suffixes]


def test_parquet_tables_are_identical(chains):
    a, b, files, _ = chains
    tables = _of(files, ".parquet")
    assert len(tables) >= 10
    for rel in tables:
        assert_parquet_equal(a / rel, b / rel)
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), f"{rel}: same table, different bytes"


def test_npz_arrays_and_bytes_are_identical(chains):
    a, b, files, _ = chains
    arrays = _of(files, ".npz")
    assert len(arrays) >= 20
    for rel in arrays:
        assert_npz_equal(a / rel, b / rel)
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), f"{rel}: same arrays, different bytes"


def test_checkpoints_hold_identical_tensors(chains):
    import torch

    a, b, files, _ = chains
    checkpoints = _of(files, ".pt")
    assert checkpoints
    for rel in checkpoints:
        x, y = (torch.load(root / rel, map_location="cpu", weights_only=True) for root in (a, b))
        assert x["settings_json"] == y["settings_json"]
        assert x["state_dict"].keys() == y["state_dict"].keys()
        for k in x["state_dict"]:
            assert torch.equal(x["state_dict"][k], y["state_dict"][k]), f"{rel}: {k} differs"


def test_every_file_is_the_same_bytes_manifests_and_metrics_included(chains):
    """Nothing volatile is left outside run_info.json: manifests (with every input and output hash, the
    checkpoints' and metrics.json's included), metrics.json, pictures and tables, byte for byte."""
    a, b, files, _ = chains
    assert any(f.name == "metrics.json" for f in files) and any(f.suffix == ".pt" for f in files)
    different = [str(rel) for rel in files if (a / rel).read_bytes() != (b / rel).read_bytes()]
    assert different == []
    for rel in _of(files, ".json"):
        assert json.loads((a / rel).read_text()) == json.loads((b / rel).read_text()), rel


def test_manifest_hashes_match_the_files(chains):
    """The sha256 each manifest records for its inputs and outputs is that of the file on disk."""
    from schemas.io import file_sha256
    from schemas.manifest import read_manifest

    a, _, files, _ = chains
    checked = 0
    for rel in files:
        if rel.name == "manifest.json":
            manifest = read_manifest(a / rel)
            for path, sha in {**manifest.inputs, **manifest.outputs}.items():
                assert file_sha256(a.parent / path) == sha, f"{rel}: {path}"
                checked += 1
    assert checked >= 14


def _not_renamed(chains) -> list[str]:
    a, _, files, renamed = chains
    return sorted(f"artifacts/{rel.as_posix()}" for rel in files if str((a / rel).resolve()) not in renamed)


def test_artifacts_are_written_by_rename(chains):
    offenders = _not_renamed(chains)
    assert offenders == [], f"written in place, not temp file + rename: {offenders}"

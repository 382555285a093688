"""DVC as its users use it, in a `pipeline init` workspace (fake stages a → b → c): the run-cache brings a result
back when params return to it, `dvc exp run` / `dvc exp show` compare experiments by their metrics, and a remote
round trip (push, fresh clone, pull) leaves `pipeline run` nothing to do."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from pipeline_fake_stages import read_runs

pytestmark = [pytest.mark.slow, pytest.mark.filterwarnings("ignore::DeprecationWarning:dvc.*")]


def _command(ws: Path, *args: str) -> str:
    """A command in the workspace the way a user types it (``dvc`` is this interpreter's DVC, ``pipeline`` on
    PATH for DVC's stage commands); fails the test with its output when it fails."""
    env = dict(os.environ, DVC_NO_ANALYTICS="1", PATH=os.pathsep.join([str(Path(sys.executable).parent),
                                                                       os.environ.get("PATH", "")]))
    argv = [sys.executable, "-m", "dvc", *args[1:]] if args[0] == "dvc" else list(args)
    proc = subprocess.run(argv, cwd=ws, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, f"{' '.join(args)}:\n{proc.stdout}\n{proc.stderr}"
    return proc.stdout


def test_the_run_cache_brings_a_result_back_when_params_return(cli, workspace):
    run = lambda *sets: cli("run", "--workspace", workspace, *[f"--set={s}" for s in sets])  # noqa: E731
    assert run().exit_code == 0 and read_runs(workspace) == ["a", "b", "c"]
    first = {name: (workspace / "artifacts" / name / "out.txt").read_text() for name in "abc"}
    assert run("a.n=5").exit_code == 0 and read_runs(workspace) == ["a", "b", "c"]
    result = run("a.n=3")
    assert result.exit_code == 0, result.output
    assert read_runs(workspace) == [], "back to the first params: nothing recomputed"
    assert {name: (workspace / "artifacts" / name / "out.txt").read_text() for name in "abc"} == first
    assert "nothing to do" in cli("run", "--workspace", workspace).output


def test_experiments_are_compared_by_their_metrics(workspace):
    for name, tags in (("two-tags", "[1,2]"), ("three-tags", "[1,2,3]")):
        _command(workspace, "dvc", "exp", "run", "--name", name, "--set-param", f"c.tags={tags}")
    shown = json.loads(_command(workspace, "dvc", "exp", "show", "--json"))
    runs = {exp["name"]: exp["data"] for entry in shown for exp in entry.get("experiments") or []
            for exp in exp["revs"]}
    assert set(runs) == {"two-tags", "three-tags"}
    acc = {name: data["metrics"]["artifacts/metrics.json"]["data"]["zero_annotation"]["acc30"]
           for name, data in runs.items()}
    assert acc == {"two-tags": 0.2, "three-tags": 0.3}
    table = _command(workspace, "dvc", "exp", "show", "--no-pager", "--md")
    assert "zero_annotation.acc30" in table and "three-tags" in table


def test_a_remote_round_trip_leaves_nothing_to_do(cli, workspace, tmp_path):
    assert cli("run", "--workspace", workspace).exit_code == 0 and read_runs(workspace) == ["a", "b", "c"]
    _command(workspace, "dvc", "remote", "add", "--default", "store", str(tmp_path / "remote"))
    _command(workspace, "git", "add", "-A")
    _command(workspace, "git", "commit", "-q", "-m", "a run")
    _command(workspace, "dvc", "push")
    clone = tmp_path / "clone"
    _command(tmp_path, "git", "clone", "-q", str(workspace), str(clone))
    assert not (clone / "artifacts" / "a").exists(), "outputs travel through the remote, not git"
    _command(clone, "dvc", "pull")
    for name in "abc":
        assert (clone / "artifacts" / name / "out.txt").read_text() == \
            (workspace / "artifacts" / name / "out.txt").read_text()
    result = cli("run", "--workspace", clone)
    assert result.exit_code == 0 and "nothing to do: all stages are up to date" in result.output, result.output
    assert read_runs(clone) == []

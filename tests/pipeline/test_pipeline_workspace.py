"""`pipeline init` + `pipeline run` through DVC, with the fake stages a → b → c (pipeline_fake_stages.py)."""

from __future__ import annotations

import configparser
import re
import shutil
import subprocess
from pathlib import Path

import pytest
import yaml
from pipeline_fake_stages import read_runs

REPO = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning:dvc.*")


def _ran(result) -> list[str]:
    assert result.exit_code == 0, result.output
    if "nothing to do" in result.output:
        return []
    match = re.search(r"ran \d+ stage\(s\): (.+)", result.output)
    assert match, result.output
    return [s.strip() for s in match.group(1).split(",")]


def test_init_makes_a_self_contained_offline_workspace(workspace):
    from pipeline.dvc_graph import build_dvc_yaml

    assert yaml.safe_load((workspace / "dvc.yaml").read_text()) == build_dvc_yaml("workspace")
    params = yaml.safe_load((workspace / "params.yaml").read_text())
    assert params["a"] == {"n": 3, "word": "x"} and list(params) == ["base", "executor", "a", "b", "c"]
    assert "# preset: default" in (workspace / "params.yaml").read_text()
    config = configparser.ConfigParser()
    config.read(workspace / ".dvc" / "config")
    assert not config.has_option("core", "no_scm"), "a git workspace: DVC's experiments need git"
    assert config.get("core", "analytics").lower() == "false"
    assert config.get("core", "autostage").lower() == "false"
    assert "/artifacts/**/.*" in (workspace / ".dvcignore").read_text()  # hidden temp files of atomic writes
    assert "/artifacts/.resume/" in (workspace / ".gitignore").read_text()
    git = lambda *args: subprocess.run(["git", *args], cwd=workspace, capture_output=True, text=True,  # noqa: E731
                                       check=True).stdout
    assert len(git("log", "--oneline").splitlines()) == 1, "the set-up is the first commit"
    assert set(git("ls-files").split()) >= {"params.yaml", "dvc.yaml", ".dvc/config", ".gitignore", ".dvcignore"}
    assert git("status", "--porcelain") == "", "nothing left uncommitted"


def test_init_no_git_makes_dvc_alone(cli, fake_registry, tmp_path):
    ws = tmp_path / "ws"
    result = cli("init", ws, "--no-git")
    assert result.exit_code == 0, result.output
    config = configparser.ConfigParser()
    config.read(ws / ".dvc" / "config")
    assert config.get("core", "no_scm").lower() == "true" and not (ws / ".git").exists()


def test_init_keeps_an_existing_params_yaml_unless_forced(cli, workspace):
    result = cli("init", workspace, "--preset", "paper")
    assert result.exit_code == 0 and "kept the existing" in result.output
    assert yaml.safe_load((workspace / "params.yaml").read_text())["a"]["n"] == 3
    result = cli("init", workspace, "--preset", "paper", "--force")
    assert result.exit_code == 0, result.output
    assert yaml.safe_load((workspace / "params.yaml").read_text())["a"] == {"n": 5, "word": "paper"}


@pytest.mark.slow
def test_run_reruns_only_what_a_change_needs(cli, workspace):
    ws = ["--workspace", workspace]
    first = cli("run", *ws)
    assert _ran(first) == ["a", "b", "c"] and read_runs(workspace) == ["a", "b", "c"]
    assert "rejected 1: too small" in first.output  # the per-stage summary from the manifests
    assert (workspace / "artifacts" / "metrics.json").is_file() and (workspace / "dvc.lock").is_file()

    again = cli("run", *ws)
    assert "nothing to do: all stages are up to date" in again.output
    assert _ran(again) == [] and read_runs(workspace) == []

    assert _ran(cli("run", *ws, "--set", "c.tags=[3]")) == ["c"] and read_runs(workspace) == ["c"]
    assert yaml.safe_load((workspace / "params.yaml").read_text())["c"]["tags"] == [3]
    assert _ran(cli("run", *ws, "--set", "b.scale=2")) == ["b", "c"] and read_runs(workspace) == ["b", "c"]
    assert "# set: c.tags=[3]" in (workspace / "params.yaml").read_text()

    assert _ran(cli("run", *ws, "--stage", "b", "--force")) == ["b"] and read_runs(workspace) == ["b"]
    status = cli("status", *ws)
    assert status.exit_code == 0, status.output
    assert re.search(r"c: out of date", status.output) and "a: up to date" in status.output

    assert _ran(cli("run", *ws, "--stage", "a")) == []
    assert _ran(cli("run", *ws)) == ["c"] and read_runs(workspace) == ["c"]

    # --preset rebuilds params.yaml: paper changes a and b, so everything downstream of a reruns
    assert _ran(cli("run", *ws, "--preset", "paper")) == ["a", "b", "c"]
    assert yaml.safe_load((workspace / "params.yaml").read_text())["c"]["tags"] == [1, 2]  # sets dropped

    # a failing stage: red message, exit code 2, no traceback; the failure is what DVC reports
    failed = cli("run", *ws, "--set", "c.fail=true")
    assert failed.exit_code == 2, failed.output
    assert "failed to reproduce 'c'" in failed.output and "Traceback" not in failed.output


def test_a_bad_set_changes_nothing(cli, workspace):
    before = (workspace / "params.yaml").read_text()
    result = cli("run", "--workspace", workspace, "--set", "b.mode=weird")
    assert result.exit_code == 2 and "b.mode = 'weird'" in result.output
    assert (workspace / "params.yaml").read_text() == before and not (workspace / "artifacts").exists()


def test_stage_runs_one_stage_directly_and_prints_its_summary(cli, workspace):
    result = cli("stage", "a", "--workspace", workspace)
    assert result.exit_code == 0, result.output
    assert "a: items 2" in result.output and (workspace / "artifacts" / "a" / "manifest.json").is_file()
    result = cli("stage", "b", "--workspace", workspace, "--shard", "5/2")
    assert result.exit_code == 2 and "--shard" in result.output


def test_real_registry_workspace_parses_in_dvc(cli, tmp_path):
    """The generated dvc.yaml of the real registry is valid DVC (both flavours), without running anything."""
    from dvc.repo import Repo

    from pipeline import dvc_driver
    from pipeline.dvc_graph import render_dvc_yaml
    from stages.registry import REGISTRY

    for flavour in ("workspace", "repo"):
        ws = tmp_path / flavour
        ws.mkdir()
        (ws / "dvc.yaml").write_text(render_dvc_yaml(flavour))
        shutil.copy(REPO / "params.yaml", ws / "params.yaml")
        dvc_driver.init(ws)
        with Repo(str(ws)) as repo:
            stages = {s.name: s for s in repo.index.stages}
            assert list(stages) == [n for n, spec in REGISTRY.items() if not spec.optional]
            evaluate = stages["evaluate"]
            assert {o.def_path for o in evaluate.outs} >= {"artifacts/evaluate", "artifacts/metrics.json"}
            folder = next(o for o in evaluate.outs if o.def_path == "artifacts/evaluate")
            assert folder.use_cache and not folder.persist


@pytest.mark.slow
def test_run_in_a_source_tree_tracks_the_code(cli, fake_registry, tmp_path):
    """A folder that looks like the repository (pyproject.toml + stages/registry.py): `pipeline run` initialises
    DVC there itself, writes the repository flavour of dvc.yaml, and a code change reruns that stage onwards."""
    src = tmp_path / "src"
    for rel in ("pyproject.toml", "stages/registry.py", "stages/base.py", "stages/a.py", "stages/b.py",
                "stages/c.py", "schemas/x.py"):
        (src / rel).parent.mkdir(parents=True, exist_ok=True)
        (src / rel).write_text("# stand-in\n")
    first = cli("run", "--workspace", src)
    assert "initialised DVC" in first.output and _ran(first) == ["a", "b", "c"]
    assert "stages/b.py" in yaml.safe_load((src / "dvc.yaml").read_text())["stages"]["b"]["deps"]
    assert (src / "params.yaml").is_file()
    (src / "stages" / "b.py").write_text("# changed\n")
    assert _ran(cli("run", "--workspace", src)) == ["b", "c"]
    assert _ran(cli("run", "--workspace", src)) == []

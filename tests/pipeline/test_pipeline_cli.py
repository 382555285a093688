"""`pipeline --help`, `dag`, error handling."""

from __future__ import annotations

import re


def test_help_lists_the_commands(cli):
    result = cli("--help")
    assert result.exit_code == 0, result.output
    for command in ("run", "stage", "init", "dag", "status", "inspect"):
        assert re.search(rf"^\s+{command}\s", result.output, re.M), f"'{command}' missing from:\n{result.output}"


def test_run_help_names_the_presets_and_options(cli):
    result = cli("run", "--help")
    assert result.exit_code == 0, result.output
    for word in ("--preset", "--stage", "--force", "--set", "smoke", "default", "paper"):
        assert word in result.output


def test_dag_prints_the_registry_in_order(cli):
    from stages.registry import REGISTRY

    result = cli("dag")
    assert result.exit_code == 0, result.output
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert [line.split()[0] for line in lines] == list(REGISTRY)
    assert "generate <- prepare, segment" in " ".join(result.output.split())
    assert "upper_bound <- prepare, segment, generate, superres" in " ".join(result.output.split())
    assert [line.split()[0] for line in lines if "optional" in line] == ["few_shot", "supervised"]


def test_dag_of_the_fake_registry(cli, fake_registry):
    result = cli("dag")
    assert result.exit_code == 0, result.output
    assert result.output.split() == ["a", "b", "<-", "a", "c", "<-", "b"]


def test_errors_are_red_messages_with_exit_code_2(cli, fake_registry, tmp_path):
    result = cli("run", "--workspace", tmp_path, "--set", "a.n=abc")
    assert result.exit_code == 2
    assert "a.n = 'abc'" in result.output and "Traceback" not in result.output


def test_debug_shows_the_exception(cli, fake_registry, tmp_path, monkeypatch):
    from stages.base import ConfigError

    monkeypatch.setenv("PIPELINE_DEBUG", "0")
    result = cli("--debug", "run", "--workspace", tmp_path, "--set", "a.n=abc")
    assert result.exit_code != 0 and isinstance(result.exception, ConfigError)


def test_run_refuses_a_folder_that_is_not_a_workspace(cli, fake_registry, tmp_path):
    result = cli("run", "--workspace", tmp_path)
    assert result.exit_code == 2
    assert "pipeline init" in result.output
    assert not (tmp_path / ".dvc").exists() and not (tmp_path / "params.yaml").exists()


def test_stage_rejects_an_unknown_stage(cli, fake_registry, tmp_path):
    result = cli("stage", "nope", "--workspace", tmp_path)
    assert result.exit_code == 2
    assert "unknown stage 'nope'" in result.output and "a, b, c" in result.output


def test_optional_commands_forward_to_their_module_lazily(cli, monkeypatch):
    """`pipeline predict|bench|export ...` forward to pipeline/<name>.py's typer `app` when that module exists."""
    import importlib.machinery
    import sys
    import types

    import typer

    from pipeline import cli as cli_module

    sub = typer.Typer()

    @sub.command()
    def hello(name: str = "world") -> None:
        print(f"hello {name}")

    module = types.ModuleType("pipeline.zz_optional")
    module.__spec__ = importlib.machinery.ModuleSpec("pipeline.zz_optional", None)
    module.app = sub
    monkeypatch.setitem(sys.modules, "pipeline.zz_optional", module)
    before = list(cli_module.app.registered_commands)
    monkeypatch.setattr(cli_module.app, "registered_commands", list(before))
    cli_module._register_lazy("zz_optional", "an optional command")
    cli_module._register_lazy("zz_absent", "a command whose module does not exist")
    assert [c.name for c in cli_module.app.registered_commands[len(before):]] == ["zz_optional"]
    result = cli("zz_optional", "--name", "pose")
    assert result.exit_code == 0, result.output
    assert "hello pose" in result.output

"""Fixtures of the pipeline tests: a fake 3-stage registry (a → b → c) and a CLI runner."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))


@pytest.fixture
def fake_registry(monkeypatch):
    """Replace the stage registry (and presets) by tests/pipeline/pipeline_fake_stages.py, in this process and
    in the `pipeline stage` commands DVC starts."""
    monkeypatch.setenv("PIPELINE_REGISTRY", "pipeline_fake_stages:REGISTRY")
    monkeypatch.syspath_prepend(str(HERE))
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(p for p in (str(HERE), str(REPO),
                                                                os.environ.get("PYTHONPATH", "")) if p))
    monkeypatch.setenv("PIPELINE_DEBUG", "0")


@pytest.fixture
def cli(monkeypatch):
    """invoke(*args) → click Result of the `pipeline` app (output = stdout + stderr)."""
    from typer.testing import CliRunner

    from pipeline.cli import app

    monkeypatch.setenv("PIPELINE_DEBUG", os.environ.get("PIPELINE_DEBUG", "0"))
    runner = CliRunner()

    def invoke(*args: str):
        return runner.invoke(app, [str(a) for a in args])

    return invoke


@pytest.fixture
def workspace(cli, fake_registry, tmp_path):
    """A `pipeline init` workspace of the fake stages (a git repository with DVC)."""
    ws = tmp_path / "ws"
    result = cli("init", ws)
    assert result.exit_code == 0, result.output
    return ws

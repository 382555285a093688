"""Where the pipeline finds its stages: ``stages.registry.REGISTRY``, or another table named by an env var.

``PIPELINE_REGISTRY=module:ATTRIBUTE`` replaces the registry (tests use a registry of tiny fake stages; the
variable is inherited by the ``pipeline stage`` commands DVC runs, so both sides see the same table). Stage
modules are imported only when a stage's Config or run() is needed, so the CLI works while some are missing.
"""

from __future__ import annotations

import importlib
import os
from pathlib import Path
from typing import Any

ENV_REGISTRY = "PIPELINE_REGISTRY"


def _override() -> tuple[Any, str] | None:
    ref = os.environ.get(ENV_REGISTRY)
    if not ref:
        return None
    module_name, _, attr = ref.partition(":")
    try:
        return importlib.import_module(module_name), attr or "REGISTRY"
    except ImportError as exc:
        raise RuntimeError(f"{ENV_REGISTRY}={ref!r} does not name an importable module ({exc})") from exc


def get_registry() -> dict[str, Any]:
    """The stage table: {name: StageSpec}, in pipeline order."""
    override = _override()
    if override is not None:
        module, attr = override
        if not hasattr(module, attr):
            raise RuntimeError(f"{ENV_REGISTRY}: module {module.__name__} has no attribute {attr!r}")
        return getattr(module, attr)
    from stages.registry import REGISTRY

    return REGISTRY


def get_presets() -> dict[str, dict[str, dict[str, Any]]]:
    """The presets: ``pipeline.presets.PRESETS``, or the ``PRESETS`` of a ``PIPELINE_REGISTRY`` module."""
    override = _override()
    if override is not None and hasattr(override[0], "PRESETS"):
        return override[0].PRESETS
    from pipeline.presets import PRESETS

    return PRESETS


def get_spec(name: str):
    registry = get_registry()
    if name not in registry:
        from stages.base import ConfigError

        raise ConfigError(f"unknown stage '{name}'; stages: {', '.join(registry)}")
    return registry[name]


def stage_module(name: str):
    """The stage's module (``spec.module``): exposes ``Config`` and ``run(params, ws, shard)``."""
    return get_spec(name).module


def sections() -> list[str]:
    """Every params.yaml section, in order: ``base`` and ``executor`` first, then each section a stage reads."""
    out = ["base", "executor"]
    for spec in get_registry().values():
        for section in spec.params:
            if section not in out:
                out.append(section)
    return out


def config_class(section: str):
    """The pydantic Config of a params section (``base`` → stages.base.BaseConfig, ``executor`` →
    stages.base.ExecutorConfig, else the stage's Config).

    Raises ConfigError for a section that is no stage, or whose Config declares another SECTION (its params
    would be read from the wrong place)."""
    from stages.base import BaseConfig, ConfigError, ExecutorConfig

    if section == "base":
        return BaseConfig
    if section == "executor":
        return ExecutorConfig
    registry = get_registry()
    if section not in registry:
        raise ConfigError(f"params section '{section}' is not a stage name; stages: {', '.join(registry)}")
    config = registry[section].module.Config
    if getattr(config, "SECTION", section) != section:
        raise ConfigError(f"stages.{section}.Config.SECTION is {config.SECTION!r}, expected {section!r}: its "
                          "params would be read from another section")
    return config


def source_root() -> Path:
    """The folder holding the ``pipeline`` package (the repository root in a source checkout)."""
    return Path(__file__).resolve().parent.parent


def is_source_tree(root: str | Path) -> bool:
    """Whether ``root`` is the repository itself (code lives in it) rather than a `pipeline init` workspace."""
    root = Path(root)
    return (root / "stages" / "registry.py").is_file() and (root / "pyproject.toml").is_file()

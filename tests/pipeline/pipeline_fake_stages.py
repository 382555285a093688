"""Three tiny stages for the pipeline tests: a → b → c, each writing ``artifacts/<name>/out.txt`` + a manifest.

Selected with ``PIPELINE_REGISTRY=pipeline_fake_stages:REGISTRY`` (the variable reaches the ``pipeline stage``
commands DVC runs, with this folder on PYTHONPATH). Each run appends its name to ``<workspace>/runs.log``.
"""

from __future__ import annotations

import json
import time
import types
from dataclasses import dataclass
from typing import ClassVar, Literal

from pydantic import Field

from schemas.manifest import Rejected
from stages.base import BaseConfig, StageConfig, StageResult, Workspace, finish_stage
from stages.registry import StageSpec


class ACfg(StageConfig):
    SECTION: ClassVar[str] = "a"
    n: int = Field(3, ge=1, description="how many items")
    word: str = Field("x", description="a word")


class BCfg(StageConfig):
    SECTION: ClassVar[str] = "b"
    scale: float = Field(1.0, description="a scale")
    mode: Literal["plain", "fancy"] = Field("plain", description="a choice")


class CCfg(StageConfig):
    SECTION: ClassVar[str] = "c"
    tags: list[int] = Field(default_factory=lambda: [1, 2], description="a list")
    fail: bool = Field(False, description="raise a RuntimeError")


def _make_run(name: str, cfg_cls, upstream: tuple[str, ...]):
    def run(params: dict, ws: Workspace, shard: str | None = None):
        started = time.time()
        base, cfg = BaseConfig.from_params(params), cfg_cls.from_params(params)
        if getattr(cfg, "fail", False):
            raise RuntimeError(f"stage '{name}' failed on purpose")
        out = ws.stage_dir(name)
        out.mkdir(parents=True, exist_ok=True)
        inputs = [ws.stage_dir(u) / "out.txt" for u in upstream]
        # the run's time is in the output, so every run changes it and the stages downstream rerun
        payload = {"cfg": cfg.model_dump(), "seed": base.seed, "inputs": [p.read_text() for p in inputs],
                   "ran_at_ns": time.time_ns()}
        (out / "out.txt").write_text(json.dumps(payload, sort_keys=True))
        outputs = [out / "out.txt"]
        if name == "c":
            # keyed by protocol like the real metrics.json; the value follows c.tags, so experiments differ
            metrics = {"zero_annotation": {"acc30": len(cfg.tags) / 10}}
            (ws.root / "artifacts" / "metrics.json").write_text(json.dumps(metrics))
            outputs.append(ws.root / "artifacts" / "metrics.json")
        with open(ws.root / "runs.log", "a") as fh:
            fh.write(name + "\n")
        rejected = [Rejected(item_id="obj1", reason="too small")] if name == "b" else []
        result = StageResult(counts={"items": 2, "rejected": len(rejected)}, rejected=rejected, outputs=outputs,
                             inputs=inputs)
        return finish_stage(ws, name, {"base": base.model_dump(), name: cfg.model_dump()}, result, started)

    return run


_UPSTREAM = {"a": (), "b": ("a",), "c": ("b",)}
MODULES = {name: types.SimpleNamespace(Config=cfg, run=_make_run(name, cfg, _UPSTREAM[name]))
           for name, cfg in (("a", ACfg), ("b", BCfg), ("c", CCfg))}


@dataclass(frozen=True)
class FakeSpec(StageSpec):
    @property
    def module(self):
        return MODULES[self.name]


REGISTRY = {
    "a": FakeSpec("a", (), ("base", "a"), description="first"),
    "b": FakeSpec("b", ("a",), ("base", "b"), description="second"),
    "c": FakeSpec("c", ("b",), ("base", "c"), description="third", metrics=("artifacts/metrics.json",)),
}

def read_runs(ws) -> list[str]:
    """The stages that ran since the last call (``runs.log``, which this call empties)."""
    from pathlib import Path

    path = Path(ws) / "runs.log"
    lines = path.read_text().split() if path.exists() else []
    path.unlink(missing_ok=True)
    return lines


PRESETS = {
    "smoke": {"a": {"n": 1}, "c": {}},
    "default": {"base": {}},
    "paper": {"a": {"n": 5, "word": "paper"}, "b": {"mode": "fancy"}},
}

"""The stage registry: one entry per stage, named like its module, its dvc stage and its params section.

The DVC graph (dvc.yaml) is generated from this table; each stage's code deps are its module's import closure
(every project file it imports, directly or not, package ``__init__`` files included), computed from the source,
so a change to any code a stage runs reruns that stage and what follows. A test checks the committed dvc.yaml,
params.yaml and this registry agree, and recomputes the closures independently.
"""

from __future__ import annotations

import ast
import hashlib
import importlib
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from types import ModuleType

from stages.base import OPTIONAL_STAGES, STAGE_NAMES

PROJECT_PACKAGES = ("meshpose", "schemas", "stages")  # the code a stage can run (pipeline/ sits above the stages)
SOURCE_ROOT = Path(__file__).resolve().parent.parent


@dataclass(frozen=True)
class StageSpec:
    name: str
    upstream: tuple[str, ...] = ()
    params: tuple[str, ...] = ()
    metrics: tuple[str, ...] = ()
    plots: tuple[str, ...] = ()
    description: str = ""
    optional: bool = False  # outside the default DVC graph (the bench runs it)

    @property
    def module(self) -> ModuleType:
        return importlib.import_module(f"stages.{self.name}")

    @property
    def out(self) -> str:
        return f"artifacts/{self.name}"

    def code_files(self, root: Path | None = None) -> list[str]:
        """The stage's code: its module's import closure, as sorted paths relative to the source root."""
        return list(import_closure(f"stages.{self.name}", root or SOURCE_ROOT))


REGISTRY: dict[str, StageSpec] = {spec.name: spec for spec in [
    StageSpec("prepare", (), ("base", "prepare"),
              description="unannotated images (+ hidden ground truth) from the configured source"),
    StageSpec("segment", ("prepare",), ("base", "segment"),
              description="segment each object and crop it centred on white"),
    StageSpec("generate", ("prepare", "segment"), ("base", "generate"),
              description="novel views per object (Zero-1-to-3 ONNX or the emulator)"),
    StageSpec("superres", ("generate",), ("base", "superres"),
              description="upsample the view sets (Real-ESRGAN ONNX or Lanczos)"),
    StageSpec("train", ("superres", "segment"), ("base", "train"),
              description="one neural mesh per instance with a shared contrastive encoder"),
    StageSpec("merge", ("train", "superres", "segment"), ("base", "train", "merge"),
              description="align and merge the instance meshes into one category model"),
    StageSpec("upper_bound", ("prepare", "segment", "generate", "superres"), ("base", "train", "upper_bound"),
              description="the same training on exact views with true poses: the bound of every result"),
    StageSpec("evaluate", ("merge", "upper_bound", "segment", "prepare"), ("base", "evaluate"),
              description="render-and-compare pose estimation on the test split, each protocol's model scored",
              metrics=("artifacts/metrics.json",),
              plots=("artifacts/plots/errors.csv", "artifacts/plots/azimuth.csv")),
    StageSpec("few_shot", ("superres", "segment", "prepare"), ("base", "train", "merge", "evaluate", "few_shot"),
              description="few-shot protocol: k annotated images train the anchor mesh (bench)", optional=True),
    StageSpec("supervised", ("superres", "segment", "prepare"), ("base", "train", "evaluate", "supervised"),
              description="supervised baseline: a pose classifier on the same k annotations (bench)", optional=True),
]}

assert tuple(n for n, s in REGISTRY.items() if not s.optional) == STAGE_NAMES
assert tuple(n for n, s in REGISTRY.items() if s.optional) == OPTIONAL_STAGES


def _module_file(module: str, root: Path) -> Path | None:
    """The source file of a project module (``a.b`` → a/b.py or a/b/__init__.py), None when it is not one."""
    if module.split(".")[0] not in PROJECT_PACKAGES:
        return None
    path = root.joinpath(*module.split("."))
    if path.with_suffix(".py").is_file():
        return path.with_suffix(".py")
    if (path / "__init__.py").is_file():
        return path / "__init__.py"
    return None


def _imported_modules(path: Path, root: Path) -> frozenset[str]:
    """Dotted names every import statement of ``path`` may load (``from a import b`` may load a.b)."""
    return _parsed_imports(path, root, path.stat().st_mtime_ns)


@lru_cache(maxsize=4096)
def _parsed_imports(path: Path, root: Path, mtime_ns: int) -> frozenset[str]:  # mtime: an edit is seen
    package = list(path.relative_to(root).with_suffix("").parts[:-1])
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: up level − 1 packages from this file's package
                anchor = package[:len(package) - node.level + 1]
                base = ".".join([*anchor, base]) if base else ".".join(anchor)
            names.add(base)
            names.update(f"{base}.{alias.name}" for alias in node.names)
    return frozenset(names)


def import_closure(module: str, root: Path = SOURCE_ROOT) -> tuple[str, ...]:
    """Every project file ``module`` imports, directly or not — at module level or inside functions — with the
    ``__init__.py`` of each package on the way; sorted paths relative to ``root``."""
    start = _module_file(module, root)
    if start is None:
        raise KeyError(f"{module}: not a module of {', '.join(PROJECT_PACKAGES)} under {root}")
    seen: set[Path] = set()
    todo = [start]
    while todo:
        path = todo.pop()
        if path in seen:
            continue
        seen.add(path)
        for name in _imported_modules(path, root):
            parts = name.split(".")
            for i in range(1, len(parts) + 1):  # importing a.b.c runs a/__init__ and a/b/__init__ first
                found = _module_file(".".join(parts[:i]), root)
                if found is not None and found not in seen:
                    todo.append(found)
    return tuple(sorted(p.relative_to(root).as_posix() for p in seen))


def code_fingerprint(name: str, root: Path | None = None) -> str:
    """sha256 over the stage's code files (the same paths its dvc stage lists), so that per-object done-markers
    go stale when the code that made them changes."""
    root = root or SOURCE_ROOT
    h = hashlib.sha256()
    for rel in REGISTRY[name].code_files(root):
        h.update(rel.encode())
        h.update((root / rel).read_bytes())
    return h.hexdigest()


def stage_module(name: str) -> ModuleType:
    if name not in REGISTRY:
        raise KeyError(f"unknown stage '{name}'; stages: {list(REGISTRY)}")
    return REGISTRY[name].module

"""The architecture, enforced: the import rules between the layers, module sizes, and dvc.yaml's code deps equal
to each stage's import closure (recomputed here with a walker of its own, independent of stages.registry)."""

from __future__ import annotations

import ast
import shutil
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parent.parent
LAYERS = ("schemas", "meshpose", "stages", "pipeline")
STAGE_HELPERS = {"stages", "stages.base", "stages.registry", "stages.catalog"}
TRAINING_INTERNALS = ("meshpose.model.trainer", "meshpose.model.losses", "meshpose.model.merge",
                      "meshpose.model.neural_mesh")
MAX_LINES = 600


def _module_name(path: Path, root: Path = ROOT) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


class _Imports(ast.NodeVisitor):
    """Every module name an import statement names (module level or inside functions), relative ones resolved;
    ``from a import b`` yields a and a.b."""

    def __init__(self, package: str):
        self.package, self.names = package, set()

    def visit_Import(self, node):
        self.names.update(a.name for a in node.names)

    def visit_ImportFrom(self, node):
        if node.level:
            parent = self.package.split(".")
            parent = parent[:len(parent) - (node.level - 1)]
            base = ".".join(parent + ([node.module] if node.module else []))
        else:
            base = node.module
        self.names.add(base)
        self.names.update(f"{base}.{a.name}" for a in node.names)


def _imports(path: Path, root: Path = ROOT) -> set[str]:
    name = _module_name(path, root)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    visitor = _Imports(package)
    visitor.visit(ast.parse(path.read_text()))
    return visitor.names


def _sources(layer: str):
    return sorted((ROOT / layer).rglob("*.py"))


@pytest.mark.parametrize("layer", LAYERS)
def test_imports_only_go_downwards(layer):
    above = {"schemas": ("meshpose", "stages", "pipeline"), "meshpose": ("stages", "pipeline"),
             "stages": ("pipeline",), "pipeline": ()}[layer]
    bad = [f"{p.relative_to(ROOT)}: {name}" for p in _sources(layer) for name in _imports(p)
           if name.split(".")[0] in above]
    assert bad == []


def test_a_stage_imports_no_other_stage():
    from stages.registry import REGISTRY

    bad = []
    for path in _sources("stages"):
        me = _module_name(path)
        if me in STAGE_HELPERS or me.startswith("stages.catalog."):
            continue
        own = me.split(".")[1]
        for name in _imports(path):
            if not name.startswith("stages."):
                continue
            top = ".".join(name.split(".")[:2])
            other = top.split(".")[1]
            if top in STAGE_HELPERS or other == own or other.startswith(own + "_"):
                continue
            if other in REGISTRY or other.split("_")[0] in REGISTRY or (ROOT / "stages" / f"{other}.py").exists():
                bad.append(f"{path.relative_to(ROOT)} imports {name}")
    assert bad == []


def test_every_stage_module_is_a_registered_stage_or_its_helper():
    from stages.registry import REGISTRY

    names = {p.stem for p in (ROOT / "stages").glob("*.py")} - {"__init__", "base", "registry"}
    strays = [n for n in names if n not in REGISTRY and not any(n.startswith(s + "_") for s in REGISTRY)]
    assert strays == []


def test_the_cli_layer_imports_no_training_internals():
    bad = [f"{p.relative_to(ROOT)}: {name}" for p in _sources("pipeline") for name in _imports(p)
           if any(name == t or name.startswith(t + ".") for t in TRAINING_INTERNALS)]
    assert bad == []


def test_no_module_is_over_600_lines():
    long = [f"{p.relative_to(ROOT)}: {n}" for layer in ("meshpose", "stages", "pipeline") for p in _sources(layer)
            if (n := len(p.read_text().splitlines())) > MAX_LINES]
    assert long == []


def test_no_private_name_is_imported_across_modules():
    bad = [f"{p.relative_to(ROOT)}: {name}" for layer in LAYERS for p in _sources(layer) for name in _imports(p)
           if name.split(".")[0] in LAYERS and name.rsplit(".", 1)[-1].startswith("_")
           and not name.rsplit(".", 1)[-1].startswith("__")]
    assert bad == []


def test_code_cites_no_document_outside_the_repository():
    bad = [str(p.relative_to(ROOT)) for layer in (*LAYERS, "tests", "benchmarks") for p in
           sorted((ROOT / layer).rglob("*.py")) if "DESIGN" in p.read_text() and p.name != "test_architecture.py"]
    assert bad == []


# ------------------------------------------------------------------------------------ dvc.yaml code deps
def _closure(module: str, root: Path) -> set[str]:
    """Project files (meshpose, schemas, stages) ``module`` loads, directly or not: an independent walker."""
    def file_of(name: str) -> Path | None:
        if name.split(".")[0] not in ("meshpose", "schemas", "stages"):
            return None
        base = root / Path(*name.split("."))
        for candidate in (base.with_suffix(".py"), base / "__init__.py"):
            if candidate.is_file():
                return candidate
        return None

    found, stack = set(), [file_of(module)]
    while stack:
        path = stack.pop()
        if path in found:
            continue
        found.add(path)
        for name in _imports(path, root):
            pieces = name.split(".")
            stack += [f for i in range(len(pieces)) if (f := file_of(".".join(pieces[:i + 1]))) and f not in found]
    return {p.relative_to(root).as_posix() for p in found}


def _dvc_code_deps(root: Path = ROOT) -> dict[str, set[str]]:
    stages = yaml.safe_load((root / "dvc.yaml").read_text())["stages"]
    return {name: {d for d in st.get("deps", []) if not d.startswith("artifacts/")} for name, st in stages.items()}


def _uncovered(root: Path) -> dict[str, set[str]]:
    return {name: missing for name, deps in _dvc_code_deps().items()
            if (missing := _closure(f"stages.{name}", root) - deps)}


def test_dvc_yaml_code_deps_are_each_stages_import_closure():
    deps = _dvc_code_deps()
    assert {"upper_bound", "evaluate"} <= set(deps)
    for name, listed in deps.items():
        assert listed == _closure(f"stages.{name}", ROOT), name


def test_the_closure_check_fails_when_an_import_has_no_dep(tmp_path):
    # the committed dvc.yaml against a copy of the code in which prepare imports one more module
    for layer in ("meshpose", "schemas", "stages"):
        shutil.copytree(ROOT / layer, tmp_path / layer, ignore=shutil.ignore_patterns("__pycache__"))
    assert _uncovered(tmp_path) == {}
    stage = tmp_path / "stages" / "prepare.py"
    stage.write_text(stage.read_text() + "\n\ndef _later():\n    import meshpose.viz  # noqa: F401\n")
    assert _uncovered(tmp_path) == {"prepare": {"meshpose/viz.py"}}


def test_the_registry_computes_the_same_closure_as_this_walker():
    from stages.registry import REGISTRY

    for name, spec in REGISTRY.items():
        assert set(spec.code_files()) == _closure(f"stages.{name}", ROOT), name

"""dvc.yaml is generated from the stage registry; the committed dvc.yaml and params.yaml agree with it."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parents[2]


def test_workspace_flavour_from_the_fake_registry(fake_registry):
    from pipeline.dvc_graph import build_dvc_yaml

    stages = build_dvc_yaml("workspace")["stages"]
    assert list(stages) == ["a", "b", "c"]
    assert "deps" not in stages["a"]
    assert stages["b"]["deps"] == ["artifacts/a"]
    assert stages["c"]["cmd"] == "pipeline stage c"
    assert stages["c"]["params"] == ["base", "c"]
    assert stages["c"]["outs"] == ["artifacts/c"], "cached (run-cache, push/pull), not persisted"
    assert stages["c"]["metrics"] == [{"artifacts/metrics.json": {"cache": False}}]


def test_repo_flavour_lists_the_code_of_each_stage():
    from pipeline.dvc_graph import build_dvc_yaml
    from stages.registry import REGISTRY

    stages = build_dvc_yaml("repo")["stages"]
    assert list(stages) == [name for name, spec in REGISTRY.items() if not spec.optional]
    assert "upper_bound" in stages and "few_shot" not in stages
    for name in stages:
        spec, entry = REGISTRY[name], stages[name]
        assert entry["cmd"] == f"pipeline stage {name}"
        assert entry["deps"][: len(spec.upstream)] == [f"artifacts/{u}" for u in spec.upstream]
        assert entry["deps"][len(spec.upstream):] == spec.code_files()
        for code in (f"stages/{name}.py", "stages/base.py", "schemas/io.py"):
            assert code in entry["deps"]
        assert entry["params"][0] == "base" and set(entry["params"]) == set(spec.params) | {"base"}
        assert entry["outs"] == [f"artifacts/{name}"]
        assert "executor" not in entry["params"], "where objects run must not rerun a stage"
    evaluate = stages["evaluate"]
    assert evaluate["metrics"] == [{"artifacts/metrics.json": {"cache": False}}]
    plots = {next(iter(p)): next(iter(p.values())) for p in evaluate["plots"]}
    assert plots["artifacts/plots/errors.csv"]["x"] == "image_id"
    assert plots["artifacts/plots/errors.csv"]["y"] == "error_deg"
    assert plots["artifacts/plots/azimuth.csv"]["x"] == "true_azimuth_deg"
    assert plots["artifacts/plots/azimuth.csv"]["y"] == "predicted_azimuth_deg"
    assert all(p["cache"] is False for p in plots.values())


def test_repository_root_is_detected_as_repo_flavour(tmp_path):
    from pipeline.dvc_graph import flavour_of

    assert flavour_of(REPO) == "repo"
    assert flavour_of(tmp_path) == "workspace"


def test_committed_dvc_yaml_agrees_with_the_registry():
    from pipeline.dvc_graph import render_dvc_yaml

    committed = REPO / "dvc.yaml"
    assert committed.is_file(), "dvc.yaml missing: regenerate it with `pipeline dag --write` in the repo root"
    assert yaml.safe_load(committed.read_text()) == yaml.safe_load(render_dvc_yaml("repo")), \
        "dvc.yaml is stale: regenerate it with `pipeline dag --write` in the repository root"


def test_committed_params_yaml_has_exactly_the_registry_sections():
    from pipeline.registry import sections
    from stages.registry import REGISTRY

    params = yaml.safe_load((REPO / "params.yaml").read_text())
    assert list(params) == sections()
    assert set(sections()) == {"base", "executor", *REGISTRY}
    for spec in REGISTRY.values():
        assert set(spec.params) <= set(params)


def test_committed_params_yaml_is_the_default_preset():
    from pipeline import params as P

    committed = P.load_params(REPO / "params.yaml")
    assert committed == P.resolve_params("default"), \
        "params.yaml differs from the `default` preset: `pipeline params --preset default --write`"


def test_each_stage_config_has_its_section_name():
    from pipeline.registry import config_class
    from stages.registry import REGISTRY

    for name in REGISTRY:
        assert config_class(name).SECTION == name


def test_a_config_whose_section_is_misnamed_is_a_config_error(monkeypatch):
    """A stage whose Config declares another SECTION would read another stage's params: resolving fails loudly."""
    from pipeline import params as P
    from pipeline.registry import config_class
    from stages.base import ConfigError

    config = config_class("merge")
    monkeypatch.setattr(config, "SECTION", "merged")
    with pytest.raises(ConfigError, match="SECTION is 'merged', expected 'merge'"):
        P.resolve_params("smoke")
    with pytest.raises(ConfigError, match="not a stage name"):
        config_class("mergeing")

"""params.yaml resolution: Config defaults ← preset ← --set, validated through the Configs."""

from __future__ import annotations

import pytest
import yaml

from stages.base import ConfigError


@pytest.fixture
def P(fake_registry):
    from pipeline import params

    return params


def test_defaults_come_from_the_configs(P):
    assert P.defaults() == {
        "base": {"seed": 0, "category": "car", "device": "auto", "threads": 0},
        "executor": {"kind": "local", "ray_address": None, "actors": 0},
        "a": {"n": 3, "word": "x"},
        "b": {"scale": 1.0, "mode": "plain"},
        "c": {"tags": [1, 2], "fail": False},
    }


def test_preset_is_deep_merged_over_the_defaults(P):
    params = P.resolve_params("paper")
    assert params["a"] == {"n": 5, "word": "paper"}
    assert params["b"] == {"scale": 1.0, "mode": "fancy"}
    assert params["c"] == {"tags": [1, 2], "fail": False}


@pytest.mark.parametrize(("item", "keys", "value"), [
    ("a.n=3", ["a", "n"], 3),
    ("b.scale=0.5", ["b", "scale"], 0.5),
    ("c.fail=true", ["c", "fail"], True),
    ("c.tags=[1,2]", ["c", "tags"], [1, 2]),
    ("a.word=hello world", ["a", "word"], "hello world"),
    ("base.seed=", ["base", "seed"], None),
    ("a.word=[unclosed", ["a", "word"], "[unclosed"),
])
def test_set_values_are_parsed_as_yaml(P, item, keys, value):
    assert P.parse_set(item) == (keys, value)


@pytest.mark.parametrize("item", ["a.n", "n=3", ".n=3", "a.=3"])
def test_malformed_set_is_an_error(P, item):
    with pytest.raises(ConfigError, match="section.key=value"):
        P.parse_set(item)


def test_sets_apply_over_the_preset(P):
    params = P.resolve_params("smoke", ["a.n=7", "b.scale=2", "c.tags=[4]"])
    assert params["a"] == {"n": 7, "word": "x"}
    assert params["b"]["scale"] == 2.0 and isinstance(params["b"]["scale"], float)
    assert params["c"]["tags"] == [4]


def test_unknown_key_lists_the_valid_keys(P):
    with pytest.raises(ConfigError) as err:
        P.resolve_params("default", ["b.scal=2"])
    assert "b.scal" in str(err.value) and "valid keys in 'b': scale, mode" in str(err.value)


def test_unknown_section_lists_the_valid_sections(P):
    with pytest.raises(ConfigError) as err:
        P.resolve_params("default", ["train.epochs=2"])
    assert "unknown section 'train'" in str(err.value) and "base, executor, a, b, c" in str(err.value)


def test_wrong_type_names_key_value_and_what_is_allowed(P):
    with pytest.raises(ConfigError) as err:
        P.resolve_params("default", ["b.mode=weird"])
    msg = str(err.value)
    assert "b.mode = 'weird'" in msg and "'plain' or 'fancy'" in msg
    with pytest.raises(ConfigError) as err:
        P.resolve_params("default", ["a.n=abc"])
    assert "a.n = 'abc'" in str(err.value) and "integer" in str(err.value)
    with pytest.raises(ConfigError) as err:
        P.resolve_params("default", ["a.n=0"])
    assert "a.n = 0" in str(err.value) and "greater than or equal to 1" in str(err.value)


def test_unknown_preset(P):
    with pytest.raises(ConfigError, match="presets: smoke, default, paper"):
        P.resolve_params("huge")


def test_preset_with_an_unknown_key_fails(P, monkeypatch):
    import pipeline_fake_stages as fake

    monkeypatch.setitem(fake.PRESETS, "broken", {"a": {"m": 1}})
    with pytest.raises(ConfigError, match=r"preset 'broken': unknown key 'a.m'; valid keys in 'a': n, word"):
        P.resolve_params("broken")


def test_validate_rejects_unknown_sections_and_fills_defaults(P):
    with pytest.raises(ConfigError, match="unknown params section"):
        P.validate({"zz": {}})
    assert P.validate({"a": {"n": 9}})["a"] == {"n": 9, "word": "x"}
    assert P.validate({"a": {"n": 9}})["c"] == {"tags": [1, 2], "fail": False}


def test_write_only_when_the_text_changes_and_header_round_trip(P, tmp_path):
    path = tmp_path / "params.yaml"
    params = P.resolve_params("smoke", ["c.tags=[5, 6]"])
    assert P.write_params(path, params, "smoke", ["c.tags=[5, 6]"])
    assert not P.write_params(path, params, "smoke", ["c.tags=[5, 6]"])
    assert P.load_params(path) == params == yaml.safe_load(path.read_text())
    assert P.read_header(path) == ("smoke", ["c.tags=[5, 6]"])
    assert "tags: [5, 6]" in path.read_text()


def test_merge_sets_keeps_the_last_value_per_key(P):
    assert P.merge_sets(["a.n=1", "b.scale=2"], ["a.n=3"]) == ["b.scale=2", "a.n=3"]


def test_diff_params(P):
    assert P.diff_params({"a": {"n": 1, "w": "x"}}, {"a": {"n": 2, "w": "x"}}) == ["a.n: 1 -> 2"]


def test_every_real_preset_resolves():
    from pipeline import params
    from pipeline.presets import PRESETS
    from pipeline.registry import sections

    for name in PRESETS:
        assert list(params.resolve_params(name)) == sections()

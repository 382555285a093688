"""Stage manifests and metrics documents (JSON), and config_hash."""

from __future__ import annotations

import hashlib
import json
import random

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from schemas.evaluate import Metrics, ProtocolMetrics
from schemas.manifest import Rejected, StageManifest, config_hash, read_manifest, write_manifest
from schemas.parquet import ArtifactError

CONFIG = {"base": {"seed": 0, "category": "car", "device": "auto", "threads": 0},
          "segment": {"backend": "threshold", "min_area": 0.01, "sizes": [128, 256], "extra": None}}


def _manifest(config=CONFIG) -> StageManifest:
    return StageManifest(
        stage="segment", config=config, config_hash=config_hash(config),
        inputs={"artifacts/prepare/images.parquet": "a" * 64},
        outputs={"artifacts/segment/segments.parquet": "b" * 64},
        schema_versions={"SegmentRow": 1, "segment crop": 1}, counts={"images": 40, "rejected": 1},
        rejected=[Rejected(item_id="img_7", reason="truncated JPEG", path="data/img_7.jpg"),
                  Rejected(item_id="img_9", reason="empty mask")],
        seconds=12.345)


def test_manifest_round_trip(tmp_path):
    path = tmp_path / "artifacts" / "segment" / "manifest.json"
    m = _manifest()
    write_manifest(path, m)
    back = read_manifest(path)
    assert back == m
    assert back.rejected[1].path is None
    assert json.loads(path.read_text())["config_hash"] == config_hash(CONFIG)
    assert sorted(p.name for p in path.parent.iterdir()) == ["manifest.json"]


def test_manifest_defaults(tmp_path):
    m = StageManifest(stage="prepare", config={}, config_hash=config_hash({}))
    write_manifest(tmp_path / "m.json", m)
    back = read_manifest(tmp_path / "m.json")
    assert back == m and back.inputs == {} and back.rejected == [] and back.seconds == 0.0


def test_manifest_rewrite_replaces(tmp_path):
    path = tmp_path / "m.json"
    write_manifest(path, _manifest())
    second = _manifest().model_copy(update={"seconds": 1.0})
    write_manifest(path, second)
    assert read_manifest(path).seconds == 1.0


def test_read_manifest_missing(tmp_path):
    path = tmp_path / "manifest.json"
    with pytest.raises(ArtifactError) as exc:
        read_manifest(path)
    assert str(path) in str(exc.value)


@pytest.mark.parametrize("text", ["", "{not json", "[]", '{"stage": "x"}',
                                  '{"stage": "x", "config": {}, "config_hash": "h", "counts": {"a": "many"}}'])
def test_read_manifest_invalid(tmp_path, text):
    path = tmp_path / "manifest.json"
    path.write_text(text)
    with pytest.raises(ArtifactError) as exc:
        read_manifest(path)
    assert str(path) in str(exc.value) and "invalid manifest" in str(exc.value)


# ---------------------------------------------------------------------------------------------------------------
# config_hash


def test_config_hash_is_sha256_of_canonical_json():
    cfg = {"b": [1, 2], "a": 1}
    assert config_hash(cfg) == hashlib.sha256(b'{"a": 1, "b": [1, 2]}').hexdigest()


def test_config_hash_ignores_key_order_at_every_level():
    reordered = {"segment": {"extra": None, "sizes": [128, 256], "min_area": 0.01, "backend": "threshold"},
                 "base": {"threads": 0, "device": "auto", "category": "car", "seed": 0}}
    assert list(reordered) != list(CONFIG)
    assert config_hash(reordered) == config_hash(CONFIG)


@pytest.mark.parametrize("other", [
    {**CONFIG, "base": {**CONFIG["base"], "seed": 1}},
    {**CONFIG, "base": {**CONFIG["base"], "seed": "0"}},
    {**CONFIG, "base": {**CONFIG["base"], "seed": 0.5}},
    {**CONFIG, "segment": {**CONFIG["segment"], "sizes": [256, 128]}},
    {**CONFIG, "segment": {**CONFIG["segment"], "extra": False}},
    {**CONFIG, "segment": {k: v for k, v in CONFIG["segment"].items() if k != "extra"}},
    {"base": CONFIG["base"]},
    {**CONFIG, "Base": CONFIG["base"]},
    {},
])
def test_config_hash_differs_for_different_configs(other):
    assert config_hash(other) != config_hash(CONFIG)


json_scalars = st.none() | st.booleans() | st.integers(-(2**70), 2**70) | st.text(max_size=8) | \
    st.floats(allow_nan=False, allow_infinity=False)
json_values = st.recursive(json_scalars, lambda inner: st.lists(inner, max_size=3) |
                           st.dictionaries(st.text(max_size=6), inner, max_size=3), max_leaves=12)
configs = st.dictionaries(st.text(max_size=8), json_values, max_size=5)


def _shuffled(value, rnd: random.Random):
    if isinstance(value, dict):
        items = list(value.items())
        rnd.shuffle(items)
        return {k: _shuffled(v, rnd) for k, v in items}
    if isinstance(value, list):
        return [_shuffled(v, rnd) for v in value]
    return value


FAST = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


@FAST
@given(config=configs, seed=st.integers(0, 2**32 - 1))
def test_config_hash_stable_under_any_key_order(config, seed):
    assert config_hash(_shuffled(config, random.Random(seed))) == config_hash(config)


@FAST
@given(a=configs, b=configs)
def test_config_hash_separates_configs(a, b):
    same_json = json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)
    assert (config_hash(a) == config_hash(b)) == same_json


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(config=configs)
def test_manifest_round_trip_random_config(config, tmp_path):
    m = _manifest(config)
    write_manifest(tmp_path / "m.json", m)
    back = read_manifest(tmp_path / "m.json")
    assert back == m
    assert config_hash(back.config) == back.config_hash  # the hash can be re-checked after reading


# ---------------------------------------------------------------------------------------------------------------
# metrics.json


def test_metrics_json_round_trip(tmp_path):
    m = Metrics.of([ProtocolMetrics(protocol="zero_annotation", category="car", count=40, acc30=0.8,
                                    acc10=0.5, median_deg=9.5, acc30_top3=0.9, acc30_mean_over_aligners=0.75),
                    ProtocolMetrics(protocol="upper_bound", category="car", count=40, acc30=0.9, acc10=0.6,
                                    median_deg=7.25, acc30_top3=0.95)], mode="fast")
    (tmp_path / "metrics.json").write_text(m.model_dump_json())
    assert Metrics.model_validate_json((tmp_path / "metrics.json").read_text()) == m
    assert [r.protocol for r in m.results] == ["zero_annotation", "upper_bound"]
    # keyed by protocol, so that `dvc metrics show` lists zero_annotation.acc30 and friends
    assert json.loads(m.model_dump_json())["zero_annotation"]["acc30"] == 0.8
    with pytest.raises(ValueError, match="count"):
        Metrics.model_validate({"zero_annotation": {**m.results[0].model_dump(), "count": "many"}, "mode": "fast"})

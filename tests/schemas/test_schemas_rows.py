"""Row models of every stage through write_rows/read_rows: valid rows round-trip, bad rows fail at write.

The catalogue below holds one valid row per Parquet row model; ``test_catalogue_covers_every_model`` fails
when a stage module gains a model that is not listed here, so new tables cannot slip past these tests.
"""

from __future__ import annotations

import importlib
import inspect
import math
import struct
import types
import typing
from typing import Annotated, Literal

import annotated_types
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydantic import AfterValidator, BaseModel, TypeAdapter, ValidationError
from pydantic.fields import FieldInfo

from schemas import common
from schemas.common import ObjectId, RelPath, Rotation9
from schemas.evaluate import Metrics, PredictionRow, ProtocolMetrics
from schemas.generate import TrueViewPoseRow, ViewRow
from schemas.manifest import Rejected, StageManifest
from schemas.merge import AlignmentRow
from schemas.parquet import ArtifactError, arrow_schema, read_rows, write_rows
from schemas.prepare import GtPoseRow, HiddenInstanceRow, ImageRow
from schemas.segment import SegmentRow
from schemas.train import CalibrationRow, EpochRow, InstanceMeshRow, ViewCheckRow

STAGE_MODULES = ["prepare", "segment", "generate", "train", "merge", "evaluate", "manifest"]
ROT = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]

# One valid row per Parquet row model (dicts, as a stage would build them).
VALID: dict[type[BaseModel], dict] = {
    ImageRow: dict(image_id="img_0001", split="train", path="artifacts/prepare/images/img_0001.png", width=640,
                   height=480, category="car", source="synthetic", box=[1.0, 2.5, 300.0, 200.0], downscale=0.5),
    GtPoseRow: dict(image_id="img_0001", azimuth_deg=30.0, elevation_deg=10.0, theta_deg=-2.0, distance=5.5,
                    rotation=ROT, coarse=True),
    HiddenInstanceRow: dict(image_id="img_0001", shape_id="car-07", focal_px=500.0, principal_u=320.0,
                            principal_v=240.0),
    SegmentRow: dict(image_id="img_0001", split="test", status="ok", reason=None,
                     crop_path="artifacts/segment/crops/img_0001.npz", box=[0.0, 0.0, 10.0, 10.0], crop_scale=1.5,
                     crop_offset_u=-3.0, crop_offset_v=4.0, area_fraction=0.25, border_contact=0.0),
    ViewRow: dict(object_id="img_0001", view_index=3, delta_azimuth_deg=45.0, delta_elevation_deg=-10.0,
                  nominal_azimuth_deg=45.0, nominal_elevation_deg=-10.0, nominal_theta_deg=0.0,
                  nominal_rotation=ROT, path="artifacts/generate/img_0001.npz"),
    TrueViewPoseRow: dict(object_id="img_0001", view_index=0, azimuth_deg=1.0, elevation_deg=2.0, theta_deg=3.0,
                          rotation=ROT, janus=False),
    InstanceMeshRow: dict(object_id="img_0001", mesh_index=0, num_views=8),
    CalibrationRow: dict(object_id="img_0001", elevation_deg=12.5, theta_deg=-2.5, scale=1.1, score=0.8,
                         nominal_score=0.7),
    EpochRow: dict(epoch=1, loss=0.125, fg_loss=0.12, bg_loss=0.005),
    ViewCheckRow: dict(object_id="img_0001", view_index=40, own_score=0.31, twin_score=0.42, flagged=True),
    AlignmentRow: dict(object_id="img_0001", mesh_index=2, rotation=ROT, score=0.9, feature_distance=0.3,
                       merged=True, hypothesis=1),
    PredictionRow: dict(image_id="img_0001", protocol="zero_annotation", rank=0, rotation=ROT, azimuth_deg=10.0,
                        elevation_deg=5.0, theta_deg=0.0, score=0.75, error_deg=12.5, aligner=False),
    ProtocolMetrics: dict(protocol="few_shot_7", category="car", count=40, acc30=0.8, acc10=0.5, median_deg=9.5,
                          acc30_top3=0.9),
    Rejected: dict(item_id="img_0002", reason="truncated JPEG", path="data/img_0002.jpg"),
}
# JSON documents (nested models): not Parquet tables, tested in test_schemas_manifest.py.
JSON_MODELS = [Metrics, StageManifest]   # a list: collection order must not depend on hashing (pytest-xdist)
MODELS = list(VALID)


def _ids(models):
    return [m.__name__ for m in models]


def test_catalogue_covers_every_model():
    found = set()
    for name in STAGE_MODULES:
        mod = importlib.import_module(f"schemas.{name}")
        for obj in vars(mod).values():
            if inspect.isclass(obj) and issubclass(obj, BaseModel) and obj.__module__ == mod.__name__:
                found.add(obj)
    assert found == set(VALID) | set(JSON_MODELS)


@pytest.mark.parametrize("model", JSON_MODELS, ids=_ids(JSON_MODELS))
def test_nested_models_are_not_tables(model):
    with pytest.raises(TypeError):
        arrow_schema(model)


# ---------------------------------------------------------------------------------------------------------------
# Arrow schema derivation


def test_arrow_schema_types_and_metadata():
    schema = arrow_schema(ImageRow)
    expect = {"image_id": (pa.string(), False), "split": (pa.string(), False), "path": (pa.string(), False),
              "width": (pa.int64(), False), "height": (pa.int64(), False), "category": (pa.string(), False),
              "source": (pa.string(), False), "box": (pa.list_(pa.float64()), True),
              "downscale": (pa.float64(), False)}
    assert schema.names == list(expect)
    for name, (dtype, nullable) in expect.items():
        assert schema.field(name).type == dtype, name
        assert schema.field(name).nullable is nullable, name
    assert schema.metadata == {b"model": b"ImageRow", b"schema_version": b"1"}
    seg = arrow_schema(SegmentRow)
    assert seg.field("crop_path").type == pa.string() and seg.field("crop_path").nullable
    assert seg.field("status").type == pa.string() and not seg.field("status").nullable
    assert arrow_schema(AlignmentRow).field("merged").type == pa.bool_()
    assert arrow_schema(AlignmentRow).field("rotation").type == pa.list_(pa.float64())


@pytest.mark.parametrize("model", MODELS, ids=_ids(MODELS))
def test_file_schema_matches_model(model, tmp_path):
    path = tmp_path / "t.parquet"
    write_rows(path, [VALID[model]], model)
    on_disk = pq.read_schema(path)
    assert on_disk.names == list(model.model_fields)
    assert on_disk.metadata[b"model"] == model.__name__.encode()
    assert on_disk.metadata[b"schema_version"] == str(getattr(model, "SCHEMA_VERSION", 1)).encode()


# ---------------------------------------------------------------------------------------------------------------
# Valid rows round-trip


@pytest.mark.parametrize("model", MODELS, ids=_ids(MODELS))
def test_valid_row_round_trips(model, tmp_path):
    path = tmp_path / f"{model.__name__}.parquet"
    row = model.model_validate(VALID[model])
    other = model.model_validate({**VALID[model]})
    assert write_rows(path, [row, other], model) == 2
    back = read_rows(path, model)
    assert all(type(r) is model for r in back)
    assert back == [row, other]


@pytest.mark.parametrize("model", MODELS, ids=_ids(MODELS))
def test_defaults_and_nulls_round_trip(model, tmp_path):
    """Only the required fields given: defaults (None for optional fields) survive the file."""
    minimal = {k: v for k, v in VALID[model].items() if model.model_fields[k].is_required()}
    path = tmp_path / "t.parquet"
    write_rows(path, [minimal], model)
    assert read_rows(path, model) == [model.model_validate(minimal)]


@pytest.mark.parametrize("model", MODELS, ids=_ids(MODELS))
def test_empty_table_round_trips(model, tmp_path):
    path = tmp_path / "t.parquet"
    assert write_rows(path, [], model) == 0
    assert read_rows(path, model) == []
    assert pq.read_schema(path).names == list(model.model_fields)


def test_rows_from_a_generator_and_from_models_write_the_same_bytes(tmp_path):
    rows = [dict(VALID[ImageRow], image_id=f"img_{i}") for i in range(5)]
    write_rows(tmp_path / "a.parquet", (r for r in rows), ImageRow)
    write_rows(tmp_path / "b.parquet", [ImageRow(**r) for r in rows], ImageRow)
    assert (tmp_path / "a.parquet").read_bytes() == (tmp_path / "b.parquet").read_bytes()


# ---------------------------------------------------------------------------------------------------------------
# Bad rows are rejected at write, naming the field


def _unwrap(annotation, metadata):
    """(base annotation, nullable, metadata) with Optional and Annotated peeled off."""
    nullable = False
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        (inner,) = [a for a in typing.get_args(annotation) if a is not type(None)]
        nullable, annotation, origin = True, inner, typing.get_origin(inner)
    metadata = list(metadata)
    if origin is Annotated:
        base, *extra = typing.get_args(annotation)
        for e in extra:
            metadata.extend(e.metadata if isinstance(e, FieldInfo) else [e])
        annotation = base
    return annotation, nullable, metadata


def _kind(info: FieldInfo) -> tuple[str, bool, list]:
    ann, nullable, meta = _unwrap(info.annotation, info.metadata)
    funcs = [m.func for m in meta if isinstance(m, AfterValidator)]
    if common.safe_relative_path in funcs:
        return "relpath", nullable, meta
    if common._check_rotation in funcs:
        return "rotation", nullable, meta
    if any(getattr(m, "pattern", None) for m in meta):
        return "object_id", nullable, meta
    if typing.get_origin(ann) is Literal:
        return "literal", nullable, meta
    if ann == list[float]:
        return "float_list", nullable, meta
    if ann in (int, float, str, bool):
        return ann.__name__, nullable, meta
    raise TypeError(f"the tests do not know field type {info.annotation}: extend _kind")


WRONG_TYPE = {"int": "not-an-int", "float": "not-a-float", "str": 12345, "bool": "maybe", "literal": "bogus",
              "float_list": "abc", "rotation": "abc", "object_id": 12345, "relpath": 12345}
EXTRA_BAD = {
    "rotation": [("8_floats", [0.0] * 8), ("10_floats", [0.0] * 10), ("text_items", ["a"] * 9)],
    "object_id": [("slash", "a/b"), ("empty", ""), ("space", "a b"), ("dotdot", ".."), ("dot", "."),
                  ("hidden", ".hidden"), ("newline", "abc\n"), ("backslash", "a\\b"), ("non_ascii", "é")],
    "relpath": [("absolute", "/etc/passwd"), ("dotdot", "../outside.png"), ("inner_dotdot", "a/../../x.png"),
                ("trailing_dotdot", "a/.."), ("home", "~/x.png")],
    "float_list": [("text_items", ["a", "b"])],
}


def _bad_cases():
    cases = []
    for model in MODELS:
        for name, info in model.model_fields.items():
            kind, _, meta = _kind(info)
            cases.append((model, name, "wrong_type", WRONG_TYPE[kind]))
            if info.is_required():
                cases.append((model, name, "missing", ...))
            for label, value in EXTRA_BAD.get(kind, []):
                cases.append((model, name, label, value))
            for m in meta:
                if isinstance(m, annotated_types.Gt):
                    cases.append((model, name, "not_gt", m.gt))
                if isinstance(m, annotated_types.Ge):
                    cases.append((model, name, "not_ge", m.ge - 1))
            if kind in ("float",) and any(isinstance(m, annotated_types.Gt) for m in meta):
                cases.append((model, name, "nan_not_gt", math.nan))
    return cases


BAD = _bad_cases()


@pytest.mark.parametrize(("model", "field", "label", "value"), BAD,
                         ids=[f"{m.__name__}.{f}-{lab}" for m, f, lab, _ in BAD])
def test_bad_row_rejected_at_write(model, field, label, value, tmp_path):
    path = tmp_path / "t.parquet"
    write_rows(path, [VALID[model]], model)
    before = path.read_bytes()
    row = dict(VALID[model])
    if value is ...:
        del row[field]
    else:
        row[field] = value
    with pytest.raises(ValidationError) as exc:
        write_rows(path, [VALID[model], row], model)
    assert {e["loc"][0] for e in exc.value.errors()} == {field}
    assert field in str(exc.value)
    assert path.read_bytes() == before  # nothing written
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.parquet"]


def test_bad_cases_cover_the_requested_kinds():
    labels = {(m, f, lab) for m, f, lab, _ in BAD}
    assert (ImageRow, "split", "wrong_type") in labels
    assert (ImageRow, "width", "missing") in labels
    assert (SegmentRow, "status", "wrong_type") in labels  # a bad Literal
    assert (GtPoseRow, "rotation", "8_floats") in labels
    assert (ViewRow, "nominal_rotation", "8_floats") in labels
    assert (ViewRow, "object_id", "slash") in labels
    assert (ViewRow, "path", "absolute") in labels and (ViewRow, "path", "dotdot") in labels
    assert (SegmentRow, "crop_path", "absolute") in labels  # Optional[RelPath] is checked too
    assert (ImageRow, "width", "not_gt") in labels and (InstanceMeshRow, "num_views", "not_ge") in labels


def test_mutated_instance_is_revalidated_at_write(tmp_path):
    """pydantic does not validate attribute assignment; write_rows must still refuse the row."""
    row = ImageRow(**VALID[ImageRow])
    row.path = "/etc/passwd"
    with pytest.raises(ValidationError) as exc:
        write_rows(tmp_path / "t.parquet", [row], ImageRow)
    assert exc.value.errors()[0]["loc"] == ("path",)
    unchecked = ImageRow.model_construct(**{k: v for k, v in VALID[ImageRow].items() if k != "width"})
    with pytest.raises(ValidationError, match="width"):
        write_rows(tmp_path / "t.parquet", [unchecked], ImageRow)
    assert not (tmp_path / "t.parquet").exists()


def test_wrong_model_instance_rejected(tmp_path):
    with pytest.raises(ValidationError):
        write_rows(tmp_path / "t.parquet", [EpochRow(**VALID[EpochRow])], ImageRow)


# ---------------------------------------------------------------------------------------------------------------
# The shared field types on their own


@pytest.mark.parametrize("value", ["a", "img_0001", "car-07", "A.b_c-9", "x..y", "a.", "_", "-", "0"])
def test_object_id_accepts(value):
    assert TypeAdapter(ObjectId).validate_python(value) == value


@pytest.mark.parametrize("value", [v for _, v in EXTRA_BAD["object_id"]] + ["a\tb", "a:b", "a\x00b"])
def test_object_id_rejects(value):
    with pytest.raises(ValidationError):
        TypeAdapter(ObjectId).validate_python(value)


@pytest.mark.parametrize("value", ["a.png", "artifacts/prepare/x.png", "a..b/c", "./a", "a/./b", ".hidden/x"])
def test_relpath_accepts(value):
    assert TypeAdapter(RelPath).validate_python(value) == value


@pytest.mark.parametrize("value", [v for _, v in EXTRA_BAD["relpath"]] + ["//server/share", "..", "a/b/../../.."])
def test_relpath_rejects(value):
    with pytest.raises(ValidationError, match="relative"):
        TypeAdapter(RelPath).validate_python(value)


def test_rotation9_length():
    ta = TypeAdapter(Rotation9)
    assert ta.validate_python(ROT) == ROT
    for n in (0, 1, 8, 10, 16):
        with pytest.raises(ValidationError, match="9 floats"):
            ta.validate_python([0.0] * n)


# ---------------------------------------------------------------------------------------------------------------
# Invalid values written behind write_rows' back are caught by read_rows


@pytest.mark.parametrize(("field", "value"), [("image_id", "a/b"), ("path", "/abs.png"), ("path", "../x.png"),
                                              ("split", "validation"), ("width", 0)])
def test_read_validates_each_row(field, value, tmp_path):
    path = tmp_path / "bad.parquet"
    good = ImageRow(**VALID[ImageRow]).model_dump()
    bad = dict(good, **{field: value})
    pq.write_table(pa.Table.from_pylist([good, bad], schema=arrow_schema(ImageRow)), path)
    with pytest.raises(ArtifactError) as exc:
        read_rows(path, ImageRow)
    msg = str(exc.value)
    assert str(path) in msg and "row 1" in msg and field in msg


# ---------------------------------------------------------------------------------------------------------------
# Property-based: random rows round-trip bit-exactly, and writing is deterministic

_ID_FIRST = "ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789_-"
object_ids = st.builds(lambda a, b: a + b, st.sampled_from(_ID_FIRST),
                       st.text(alphabet=_ID_FIRST + ".", max_size=12))
rel_paths = st.lists(object_ids, min_size=1, max_size=4).map("/".join)
any_float = st.floats(allow_nan=True, allow_infinity=True)
texts = st.text(max_size=20)
INT64 = st.integers(-(2**63), 2**63 - 1)


def field_strategy(info: FieldInfo) -> st.SearchStrategy:
    kind, nullable, meta = _kind(info)
    ann, _, _ = _unwrap(info.annotation, [])
    gt = next((m.gt for m in meta if isinstance(m, annotated_types.Gt)), None)
    ge = next((m.ge for m in meta if isinstance(m, annotated_types.Ge)), None)
    if kind == "int":
        lo = gt + 1 if gt is not None else ge if ge is not None else -(2**63)
        strat = st.integers(lo, 2**63 - 1)
    elif kind == "float":
        le = next((m.le for m in meta if isinstance(m, annotated_types.Le)), None)
        if gt is not None:
            strat = st.floats(min_value=gt, max_value=le, exclude_min=True)
        elif ge is not None or le is not None:
            strat = st.floats(min_value=ge, max_value=le, allow_nan=False)
        else:
            strat = any_float
    else:
        strat = {"str": texts, "bool": st.booleans(), "object_id": object_ids, "relpath": rel_paths,
                 "literal": st.sampled_from(typing.get_args(ann)) if kind == "literal" else None,
                 "float_list": st.lists(any_float, max_size=6),
                 "rotation": st.lists(any_float, min_size=9, max_size=9)}[kind]
    return st.none() | strat if nullable else strat


def rows_of(model):
    return st.lists(st.fixed_dictionaries({n: field_strategy(i) for n, i in model.model_fields.items()}),
                    max_size=6)


def same(a, b) -> bool:
    """Bit-exact equality: NaN payloads and the sign of zero count."""
    if isinstance(a, float) or isinstance(b, float):
        return type(a) is type(b) and struct.pack("<d", a) == struct.pack("<d", b)
    if isinstance(a, list):
        return isinstance(b, list) and len(a) == len(b) and all(same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    return type(a) is type(b) and a == b


FAST = settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                       HealthCheck.too_slow])


@pytest.mark.parametrize("model", MODELS, ids=_ids(MODELS))
def test_random_rows_round_trip_and_write_deterministically(model, tmp_path):
    @FAST
    @given(rows=rows_of(model))
    def check(rows):
        a, b = tmp_path / "a.parquet", tmp_path / "b.parquet"
        assert write_rows(a, rows, model) == len(rows)
        back = read_rows(a, model)
        want = [model.model_validate(r).model_dump() for r in rows]
        got = [r.model_dump() for r in back]
        assert same(got, want), (got, want)
        write_rows(b, [model.model_validate(r) for r in rows], model)
        assert a.read_bytes() == b.read_bytes()

    check()


def test_same_helper_is_strict():
    assert same([math.nan], [math.nan]) and not same([0.0], [-0.0]) and not same(1, 1.0) and not same(1, True)


@FAST
@given(ids=st.lists(object_ids, min_size=1, max_size=5))
def test_generated_object_ids_are_accepted(ids):
    ta = TypeAdapter(ObjectId)
    assert [ta.validate_python(i) for i in ids] == ids


@settings(max_examples=60, deadline=None)
@given(value=st.text(alphabet=st.sampled_from("aZ09_-./ \\\n\x00é~:") | st.characters(), max_size=4))
def test_object_id_is_exactly_the_safe_alphabet(value):
    ok = bool(value) and value[0] in _ID_FIRST and all(c in _ID_FIRST + "." for c in value)
    try:
        TypeAdapter(ObjectId).validate_python(value)
        accepted = True
    except ValidationError:
        accepted = False
    assert accepted == ok

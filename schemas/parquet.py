"""Parquet codec: rows are pydantic models; the Arrow schema is derived from the model's fields.

Reading checks every column's presence and type against the model before any row is built, and validates each
row, so a bad file fails with its path, the column and what was expected.
"""

from __future__ import annotations

import types
import typing
from pathlib import Path
from typing import Literal, TypeVar

import pyarrow as pa
import pyarrow.parquet as pq
from pydantic import BaseModel, ValidationError

from schemas.io import ArtifactError, atomic_path

__all__ = ["ArtifactError", "arrow_schema", "write_rows", "read_rows"]

Row = TypeVar("Row", bound=BaseModel)


_SCALARS: dict[type, pa.DataType] = {int: pa.int64(), float: pa.float64(), str: pa.string(), bool: pa.bool_()}


def _arrow_type(annotation) -> tuple[pa.DataType, bool]:
    """(arrow type, nullable) for a field annotation."""
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if origin in (typing.Union, types.UnionType):
        non_none = [a for a in args if a is not type(None)]
        if len(non_none) != 1:
            raise TypeError(f"unsupported union {annotation}")
        return _arrow_type(non_none[0])[0], True
    if origin is Literal:
        kinds = {type(a) for a in args}
        if len(kinds) != 1:
            raise TypeError(f"mixed Literal {annotation}")
        return _SCALARS[kinds.pop()], False
    if origin in (list, tuple):
        inner = args[0]
        return pa.list_(_arrow_type(inner)[0]), False
    if typing.get_origin(annotation) is typing.Annotated:
        return _arrow_type(args[0])
    if annotation in _SCALARS:
        return _SCALARS[annotation], False
    raise TypeError(f"unsupported field type {annotation}")


def arrow_schema(model: type[BaseModel]) -> pa.Schema:
    fields = []
    for name, info in model.model_fields.items():
        dtype, nullable = _arrow_type(info.annotation)
        fields.append(pa.field(name, dtype, nullable=nullable))
    return pa.schema(fields, metadata={"model": model.__name__, "schema_version": str(_version(model))})


def _version(model: type[BaseModel]) -> int:
    return int(getattr(model, "SCHEMA_VERSION", 1))


def write_rows(path: str | Path, rows: typing.Iterable[Row | dict], model: type[Row]) -> int:
    """Validate ``rows`` against ``model`` and write them atomically as Parquet. Returns the row count."""
    # instances are re-validated too: pydantic does not check attribute assignment or model_construct
    validated = [model.model_validate(r.model_dump() if isinstance(r, BaseModel) else r) for r in rows]
    schema = arrow_schema(model)
    columns = {name: [getattr(r, name) for r in validated] for name in model.model_fields}
    table = pa.table(columns, schema=schema)
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp)
    return len(validated)


def read_rows(path: str | Path, model: type[Row]) -> list[Row]:
    """Read a Parquet table written by :func:`write_rows`, checking columns and types first."""
    path = Path(path)
    if not path.is_file():
        raise ArtifactError(f"{path}: missing (expected a {model.__name__} table)")
    try:
        with open(path, "rb") as fh:  # a Python-level open: visible to audit hooks (the no-ground-truth test)
            table = pq.read_table(fh)
    except Exception as exc:  # pyarrow raises several types for corrupt files
        raise ArtifactError(f"{path}: not a readable Parquet file ({exc})") from exc
    expected = arrow_schema(model)
    for field in expected:
        if field.name not in table.column_names:
            raise ArtifactError(f"{path}: column '{field.name}' missing (expected {field.type}); "
                                f"the file has {table.column_names}")
        actual = table.schema.field(field.name).type
        if actual != field.type and not (pa.types.is_null(actual) and field.nullable):
            raise ArtifactError(f"{path}: column '{field.name}' has type {actual}, expected {field.type}")
    rows = []
    for i, record in enumerate(table.select([f.name for f in expected]).to_pylist()):
        try:
            rows.append(model.model_validate(record))
        except ValidationError as exc:
            raise ArtifactError(f"{path}: row {i} is not a valid {model.__name__}: {exc}") from exc
    return rows

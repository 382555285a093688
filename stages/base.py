"""What every stage shares: the workspace layout, the config base class (and typed views of other stages'
sections), the resumable per-object map, and the manifest writer."""

from __future__ import annotations

import functools
import hashlib
import json
import os
import re
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Literal, TypeVar

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from schemas.io import atomic_write_text, file_sha256
from schemas.manifest import Rejected, StageManifest, config_hash, write_manifest

Model = TypeVar("Model", bound=BaseModel)

STAGE_NAMES = ("prepare", "segment", "generate", "superres", "train", "merge", "upper_bound", "evaluate")
# Stages outside the default DVC graph: the bench's annotated protocols (run with `pipeline stage NAME`).
OPTIONAL_STAGES = ("few_shot", "supervised")
RESUME_DIR = ".resume"  # artifacts/.resume/<stage>/: per-object outputs and their done-markers (Workspace.resume_path)


class ConfigError(ValueError):
    """A params section is wrong: the message names the key, the value and what is allowed."""


class StageConfig(BaseModel):
    """Base of every stage's Config: unknown keys are rejected with the list of valid ones."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True)
    SECTION: ClassVar[str] = ""

    @model_validator(mode="before")
    @classmethod
    def _reject_unknown(cls, data: Any) -> Any:
        if isinstance(data, dict):
            unknown = sorted(set(data) - set(cls.model_fields))
            if unknown:
                raise ValueError(f"unknown key(s) {unknown} in section '{cls.SECTION}'; "
                                 f"valid keys: {sorted(cls.model_fields)}")
        return data

    @classmethod
    def from_params(cls, params: dict[str, Any]):
        section = params.get(cls.SECTION, {}) or {}
        try:
            return cls.model_validate(section)
        except ValidationError as exc:
            raise ConfigError(format_validation_error(cls.SECTION, exc, section)) from None


def format_validation_error(section: str, exc: ValidationError, values: dict) -> str:
    lines = [f"invalid params in section '{section}':"]
    for err in exc.errors():
        key = ".".join(str(p) for p in err["loc"]) or "(section)"
        value = values.get(err["loc"][0]) if err["loc"] else values
        lines.append(f"  {section}.{key} = {value!r}: {err['msg']}")
    return "\n".join(lines)


class BaseConfig(StageConfig):
    """params.yaml `base`: settings every stage sees."""

    SECTION: ClassVar[str] = "base"
    seed: int = Field(0, ge=0, description="master seed (numpy seeds are ≥ 0); every random draw derives from it")
    category: str = Field("car", description="object category the pipeline learns")
    device: str = Field("auto", description="'auto' (CUDA when available), 'cpu', 'cuda' or 'cuda:N' ('mps' too)")
    threads: int = Field(0, ge=0, description="torch CPU threads; 0 = all cores")

    @field_validator("device")
    @classmethod
    def _known_device(cls, v: str) -> str:
        return check_device(v)


class ExecutorConfig(StageConfig):
    """params.yaml `executor`: where the per-object stages (segment, generate, superres) compute their objects.
    No DVC stage tracks this section and no config hash includes it: it changes where objects are computed, never
    what, so switching reruns nothing and the artifacts are byte-identical either way."""

    SECTION: ClassVar[str] = "executor"
    kind: Literal["local", "ray"] = Field(
        "local", description="'local': in the stage's process; 'ray': one Ray actor per free CPU (or GPU for an "
                             "ONNX model), each building its model once (pip install meshpose[ray])")
    ray_address: str | None = Field(
        None, description="ray: null starts a local Ray on this machine; 'auto' joins the cluster `ray start` "
                          "made here; 'ray://HOST:10001' a remote cluster through Ray Client")
    actors: int = Field(0, ge=0, description="ray: how many actors; 0 = as many as the cluster's free CPUs "
                                             "(GPUs for ONNX stages) allow")


def check_device(v: str) -> str:
    """Checked at start, not first by torch in `train` after the hours of segment/generate."""
    if not re.fullmatch(r"auto|cpu|cuda(:\d+)?|mps", v):
        raise ValueError("must be 'auto', 'cpu', 'cuda', 'cuda:N' (N = GPU index) or 'mps'")
    return v


def section_as(params: dict[str, Any], section: str, model: type[Model]) -> Model:
    """The keys of another stage's params ``section`` that ``model`` declares, validated by it (its owning stage
    validates the whole section); e.g. merge reads the ``train`` section as a ``TrainConfig``."""
    values = params.get(section, {}) or {}
    try:
        return model.model_validate({k: v for k, v in values.items() if k in model.model_fields})
    except ValidationError as exc:
        raise ConfigError(format_validation_error(section, exc, values)) from None


def set_threads(base: BaseConfig) -> None:
    """torch's CPU threads from ``base.threads`` (0 keeps torch's default: all cores)."""
    if base.threads:
        import torch

        torch.set_num_threads(base.threads)


@dataclass(frozen=True)
class Workspace:
    """The on-disk layout: ``<root>/artifacts/<stage>/``; hidden ground truth under ``<stage>/hidden/``."""

    root: Path

    def stage_dir(self, stage: str) -> Path:
        return self.root / "artifacts" / stage

    def hidden_dir(self, stage: str) -> Path:
        return self.stage_dir(stage) / "hidden"

    def resume_path(self, published: Path) -> Path:
        """Where a per-object output under ``artifacts/<stage>/`` is computed and kept with its done-marker:
        ``artifacts/.resume/<stage>/...``. Outside every DVC output (DVC deletes a stage's folder before rerunning
        it, and restores it from its cache), so a crashed stage resumes after its finished objects."""
        return self.root / "artifacts" / RESUME_DIR / Path(published).resolve().relative_to(
            (self.root / "artifacts").resolve())

    def relative(self, path: Path) -> str:
        return Path(path).resolve().relative_to(self.root.resolve()).as_posix()

    def resolve(self, relative: str) -> Path:
        """A table path → an absolute path, refusing anything that escapes the workspace."""
        path = (self.root / relative).resolve()
        if self.root.resolve() not in path.parents and path != self.root.resolve():
            raise ValueError(f"path '{relative}' escapes the workspace {self.root}")
        return path


@dataclass
class StageResult:
    """What a stage reports back: counts, rejected items and the files it wrote."""

    counts: dict[str, int] = field(default_factory=dict)
    rejected: list[Rejected] = field(default_factory=list)
    outputs: list[Path] = field(default_factory=list)
    inputs: list[Path] = field(default_factory=list)


Item = TypeVar("Item")


def parse_shard(shard: str | None) -> tuple[int, int]:
    """'i/n' → (i, n); None → (0, 1)."""
    if not shard:
        return 0, 1
    try:
        i, n = (int(x) for x in shard.split("/"))
    except ValueError:
        raise ConfigError(f"--shard must look like i/n (e.g. 0/4), got {shard!r}") from None
    if not 0 <= i < n:
        raise ConfigError(f"--shard {shard!r}: need 0 ≤ i < n")
    return i, n


def map_objects(ws: Workspace, stage: str, items: Sequence[Item], key: Callable[[Item], str],
                output: Callable[[Item], Path], make_compute: Callable[[], Callable[[Item, Path], Any]],
                cfg_hash: str, shard: tuple[int, int] = (0, 1), description: str = "objects",
                inputs: Callable[[Item], str] | None = None, params: dict[str, Any] | None = None,
                needs_gpu: bool = False) -> tuple[dict[str, Any], list[str]]:
    """Compute each item whose output is missing or stale, resuming after a crash; publish every finished one.

    ``output(item)`` is the item's file in the stage folder (a DVC output, which DVC deletes before it reruns the
    stage). The item is computed into its twin in the resume store, :meth:`Workspace.resume_path`, which nothing
    deletes, and hard-linked (or copied) to ``output(item)``. ``make_compute()`` builds the computation once (a
    model session, an emulator); ``compute(item, path)`` must write ``path`` atomically and return a JSON-able
    summary, or raise :class:`ItemRejected`. Where it runs is the ``executor`` section of ``params``
    (:class:`ExecutorConfig`; in this process without it; :mod:`meshpose.parallel`), with one GPU per Ray actor
    when ``needs_gpu`` (an ONNX model), the cluster has GPUs and ``base.device`` is not 'cpu'.

    A done-marker ``<stored>.done.json`` beside each stored output records the config hash (with the fingerprint
    of the stage's code folded in) and the output's sha256; an item is skipped only when both still match, so a
    half-written, stale or old-code file is never taken as valid. Returns ({key: summary} for every finished item
    in this shard, [keys of other shards]).

    ``inputs(item)``, optional: a fingerprint of what the item is computed from (e.g. :func:`inputs_fingerprint`
    of its input files and rows). It is recorded in the marker and must match too, so an item whose upstream input
    changed is recomputed. With it a rejected item is final as well (not retried) until its inputs change; without
    it a rejected item is retried on every run. A rejected item's stale output file, if any, is removed.
    """
    from meshpose.parallel import compute_all
    from meshpose.progress import progress_bar  # rich, imported late to keep schemas-only use light
    from stages.registry import code_fingerprint

    cfg_hash = f"{cfg_hash}:{code_fingerprint(stage)[:16]}"  # new code → stale markers → recompute
    index, count = shard
    mine = [it for i, it in enumerate(items) if i % count == index]
    others = [key(it) for i, it in enumerate(items) if i % count != index]
    summaries: dict[str, Any] = {}
    todo: list[tuple[Item, str | None, Path, Path]] = []  # (item, inputs fingerprint, stored, published)
    with progress_bar(description, total=len(mine)) as advance:
        for item in mine:
            published = output(item)
            stored = ws.resume_path(published)
            done = _read_marker(_marker_of(stored))
            fingerprint = inputs(item) if inputs is not None else None
            if done and "summary" in done and done.get("config_hash") == cfg_hash and \
                    done.get("inputs") == fingerprint and _output_matches(done, stored, fingerprint is not None):
                summaries[key(item)] = done["summary"]
                _publish(stored, published)
                advance()
            else:
                todo.append((item, fingerprint, stored, published))
        jobs = [(i, item, stored) for i, (item, _, stored, _) in enumerate(todo)]
        executor = ExecutorConfig.from_params(params or {})
        wants_gpu = needs_gpu and BaseConfig.from_params(params or {}).device != "cpu"
        for i, summary in compute_all(functools.partial(_rejections_as_summaries, make_compute), jobs,
                                      on_ray=executor.kind == "ray", ray_address=executor.ray_address,
                                      actors=executor.actors, wants_gpu=wants_gpu):
            item, fingerprint, stored, published = todo[i]
            if isinstance(summary, dict) and "rejected" in summary:
                stored.unlink(missing_ok=True)  # an earlier run's output for an input that is now rejected
            sha = file_sha256(stored) if stored.exists() else None
            atomic_write_text(_marker_of(stored), json.dumps({"config_hash": cfg_hash, "inputs": fingerprint,
                                                               "sha256": sha, "summary": summary}))
            summaries[key(item)] = summary
            _publish(stored, published)
            advance()
    return summaries, others


def _rejections_as_summaries(make_compute: Callable[[], Callable[[Item, Path], Any]]):
    """The computation, with :class:`ItemRejected` turned into the summary ``{"rejected": reason}`` (module level:
    Ray pickles it by reference)."""
    compute = make_compute()

    def compute_or_reject(item: Item, path: Path) -> Any:
        try:
            return compute(item, path)
        except ItemRejected as rejected:
            return {"rejected": rejected.reason}

    return compute_or_reject


def _marker_of(stored: Path) -> Path:
    return stored.with_name(stored.name + ".done.json")


def _publish(stored: Path, published: Path) -> None:
    """Put the stored output at its place in the stage folder: a hard link (no copy; every write replaces files,
    never edits them, so the two names cannot diverge), or a copy where links are refused. No stored file (a
    rejected item): no published one either."""
    import shutil

    if not stored.exists():
        published.unlink(missing_ok=True)
        return
    if published.exists() and os.path.samefile(stored, published):
        return
    published.parent.mkdir(parents=True, exist_ok=True)
    staging = published.with_name(f".{published.name}.publish")  # hidden: .dvcignore'd like every temp file
    staging.unlink(missing_ok=True)
    try:
        os.link(stored, staging)
    except OSError:
        shutil.copyfile(stored, staging)
    os.replace(staging, published)


class ItemRejected(Exception):
    """Raised by a per-object computation: the item is recorded as rejected and the run goes on."""

    def __init__(self, reason: str):
        super().__init__(reason)
        self.reason = reason


def _read_marker(path: Path) -> dict | None:
    try:
        marker = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return marker if isinstance(marker, dict) else None


def _output_matches(done: dict, out: Path, final_rejection: bool) -> bool:
    """The marker's output hash is the file's (a rejected item: no file, and rejections count as final)."""
    if out.exists():
        return done.get("sha256") is not None and done.get("sha256") == file_sha256(out)
    summary = done.get("summary")
    return final_rejection and done.get("sha256") is None and isinstance(summary, dict) and "rejected" in summary


def inputs_fingerprint(*parts: Any) -> str:
    """A fingerprint for ``map_objects(inputs=...)``: sha256 over ``parts`` in order; a :class:`~pathlib.Path`
    contributes its file's sha256 (or 'missing'), a pydantic model its JSON, anything else its canonical JSON."""
    h = hashlib.sha256()
    for part in parts:
        if isinstance(part, Path):
            h.update(b"file:" + (file_sha256(part).encode() if part.is_file() else b"missing"))
        elif isinstance(part, BaseModel):
            h.update(b"model:" + part.model_dump_json().encode())
        else:
            h.update(b"value:" + json.dumps(part, sort_keys=True, default=str).encode())
        h.update(b"\0")
    return h.hexdigest()


def finish_stage(ws: Workspace, stage: str, config: dict[str, Any], result: StageResult, started: float,
                 schema_versions: dict[str, int] | None = None) -> StageManifest:
    """Write ``artifacts/<stage>/manifest.json`` and the resolved config beside the outputs."""
    out_dir = ws.stage_dir(stage)
    manifest = StageManifest(
        stage=stage, config=config, config_hash=config_hash(config),
        inputs={ws.relative(p): file_sha256(p) for p in result.inputs if p.is_file()},
        outputs={ws.relative(p): file_sha256(p) for p in result.outputs if p.is_file()},
        schema_versions=schema_versions or {}, counts=result.counts, rejected=result.rejected,
        seconds=round(time.time() - started, 3))
    # The manifest is a DVC-tracked output: keep volatile timing out of it so an identical rerun leaves it
    # byte-identical (and downstream stages up to date). Timing goes to run_info.json (.dvcignore'd).
    write_manifest(out_dir / "manifest.json", manifest.model_copy(update={"seconds": 0.0}))
    atomic_write_text(out_dir / "run_info.json", json.dumps({"seconds": manifest.seconds}))
    return manifest


def finish_shard(ws: Workspace, stage: str, config: dict[str, Any], result: StageResult, started: float,
                 done: int, elsewhere: int) -> StageManifest:
    """The manifest of a shard that finished its objects while other shards still own some: the stage's table
    is written only by the run that finds every object done."""
    result.counts = {"done_in_shard": done, "other_shards": elsewhere}
    return finish_stage(ws, stage, config, result, started)


def require_usable(stage: str, usable: int, what: str, rejected: Iterable[Rejected] = ()) -> None:
    """A stage with nothing usable fails loudly instead of writing empty outputs downstream."""
    if usable == 0:
        reasons = sorted({r.reason for r in rejected})
        raise RuntimeError(f"stage '{stage}': no usable {what}" + (f" (rejections: {reasons})" if reasons else ""))


def record_run_info(out_dir: Path, **values: Any) -> None:
    """Add non-reproducible facts of a run (timings, speeds) to ``run_info.json``, which DVC ignores."""
    path = Path(out_dir) / "run_info.json"
    info = _read_marker(path) or {}
    atomic_write_text(path, json.dumps(info | values))


def write_protocol_outcome(out_dir: Path, metrics, rows, info: dict[str, Any]) -> list[Path]:
    """An annotated protocol's scored result beside its model: ``metrics.json`` ({"metrics": ProtocolMetrics,
    "info": {...}}) and ``predictions.parquet`` (PredictionRow, no alignment). Returns the two paths."""
    from schemas.evaluate import PredictionRow
    from schemas.parquet import write_rows

    out_dir = Path(out_dir)
    write_rows(out_dir / "predictions.parquet", rows, PredictionRow)
    atomic_write_text(out_dir / "metrics.json", json.dumps({"metrics": metrics.model_dump(mode="json"),
                                                            "info": info}, indent=2, default=float))
    return [out_dir / "metrics.json", out_dir / "predictions.parquet"]

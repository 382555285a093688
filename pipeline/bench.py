"""``pipeline bench accuracy | ablation | speed``: the paper's tables on our data, as JSON + markdown + PNG.

Each bench variant is a workspace ``<out>/<suite>/<variant>/`` (default ``artifacts/bench/``) in which the stage
chain runs directly (the code `pipeline run` calls, without DVC), with ``--set``-style overrides over a preset
chosen by ``--budget``. Upstream stages are reused: a variant whose params agree with an already finished
variant up to some stage (the stage's own sections and those of every stage before it, and the stages' code)
gets those stage folders hard-linked (copied where links fail) instead of recomputed, so e.g. prepare..superres
run once per data setting and train..evaluate once per variant; train and merge are keyed by the content of the
view sets they read, so settings that differ only in their test split (a ``--test-shapes`` folder) share the
trained model. A rerun of the same command resumes (finished stages and protocols are kept; ``--fresh`` starts
over). Results: ``<out>/<suite>.json`` (every row, the
budget, the machine, the command), ``<out>/<suite>.md`` (markdown tables) and ``<out>/<suite>.png``.

- ``accuracy``: Table 1 of the paper per category (procedural car, bus, aeroplane; plus every ``--test-shapes``
  mesh folder), clean (white) and clutter backgrounds: zero-annotation (1 annotated test image aligns the frame),
  few-shot k (stages.protocols), the supervised classifier with the same k annotations, and the upper bound
  (true poses, exact views). Cells: median error °, Acc10, Acc30.
- ``ablation``: Table 3 (views per object), Table 4 (unannotated instances) and emulator noise (σ_az, Janus p),
  zero-annotation on one category (car), each with its upper bound where it differs.
- ``speed``: per-image pose inference, fast mode vs the NeMo-style reference on the same model and test images;
  training images/s; rasteriser images/s; Zero-1-to-3 sampler overhead per step; medians with their spread.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import hashlib
import importlib.util
import json
import os
import platform
import shutil
import sys
import tempfile
import time
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.markup import escape

app = typer.Typer(name="pipeline bench", no_args_is_help=True, add_completion=False, rich_markup_mode=None,
                  pretty_exceptions_enable=False,
                  help="Benchmarks: accuracy (Table 1), ablation (Tables 3, 4, emulator noise) and speed, written "
                       "as JSON + markdown + PNG under artifacts/bench/.")
console = Console(soft_wrap=True, highlight=False)

SUITES = ("accuracy", "ablation", "speed")
CATEGORIES = ("car", "bus", "aeroplane")
BACKGROUNDS = ("white", "clutter")
STATE_FILE = "bench_state.json"


# ------------------------------------------------------------------------------------------------ budgets
@dataclass(frozen=True)
class Budget:
    """Run sizes of one ``--budget``. ``sets`` are ``section.key=value`` overrides over ``preset`` applied to every
    variant; the counts below are set per variant on top of them."""

    name: str
    preset: str
    sets: tuple[str, ...]
    num_train: int  # unannotated training instances (accuracy; ablation except Table 4)
    num_test: int  # test images per data setting
    num_views: int  # views per instance (accuracy; ablation except Table 3)
    few_shot_k: tuple[int, ...]
    view_counts: tuple[int, ...]  # Table 3
    instance_counts: tuple[int, ...]  # Table 4
    sigma_azimuth_deg: tuple[float, ...]
    janus_p: tuple[float, ...]
    speed_instances: int  # training instances of the speed suite's model
    speed_images: int  # test images timed per mode
    speed_repeats: int  # timed runs of the fast mode per image (the reference runs once per image)
    speed_train_epochs: int  # epochs timed for training images/s (the first is reported as warm-up)
    speed_train_views: int  # views trained on for training images/s
    speed_reference_steps: int = 300  # Adam steps of the NeMo-style reference (NeMo: 300)
    # few-shot and supervised models see as many training images (epochs × views) as the zero-annotation model,
    # whatever k (False: the same epochs, so more annotated sets mean more steps)
    equal_steps: bool = True
    description: str = ""


_COMMON = ("evaluate.overlays=0",)
_CPU_MODEL = ("train.encoder=resnet_tiny", "superres.scale=1")
# 64-px views, d = 64, 162 vertices: about 6× cheaper per training image than the README's 128 px / d 128 / 642
_CPU_64PX = ("prepare.image_size=128", "generate.image_size=64", "train.image_size=64", "train.d=64",
             "train.icosphere_subdivisions=2", "merge.finetune_epochs=1", "merge.num_rotations=4000")

BUDGETS: dict[str, Budget] = {b.name: b for b in [
    Budget("smoke", "smoke", _COMMON + ("train.epochs=1", "merge.finetune_epochs=1", "prepare.image_size=96",
                                        "evaluate.refine_steps=3"),
           num_train=2, num_test=4, num_views=8, few_shot_k=(2, 3), view_counts=(1, 8), instance_counts=(1, 2),
           sigma_azimuth_deg=(0.0, 10.0), janus_p=(0.05, 0.2), speed_instances=2, speed_images=2, speed_repeats=2,
           speed_train_epochs=2, speed_train_views=32, speed_reference_steps=30,
           description="seconds; the tests' size (numbers mean nothing)"),
    Budget("small", "default", _COMMON + _CPU_MODEL + _CPU_64PX + (
        "train.epochs=6", "evaluate.azimuth_step_deg=10.0", "evaluate.elevation_deg=[-30.0, 60.0, 10.0]",
        "evaluate.theta_deg=[-30.0, 30.0, 10.0]", "evaluate.refine_steps=10"),
           num_train=6, num_test=12, num_views=16, few_shot_k=(3, 7, 12), view_counts=(1, 4, 16, 32),
           instance_counts=(1, 3, 6, 12), sigma_azimuth_deg=(0.0, 10.0, 20.0), janus_p=(0.0, 0.05, 0.2),
           speed_instances=3, speed_images=4, speed_repeats=3, speed_train_epochs=3, speed_train_views=96,
           description="minutes per suite on 2 CPU cores; a quick look"),
    Budget("default", "default", _COMMON + _CPU_MODEL + _CPU_64PX + (
        "train.epochs=8", "evaluate.azimuth_step_deg=7.5", "evaluate.elevation_deg=[-30.0, 60.0, 7.5]",
        "evaluate.theta_deg=[-30.0, 30.0, 7.5]", "evaluate.refine_steps=15"),
           num_train=12, num_test=24, num_views=24, few_shot_k=(7, 20, 50), view_counts=(1, 5, 10, 20, 84),
           instance_counts=(1, 5, 12, 20, 40), sigma_azimuth_deg=(0.0, 5.0, 10.0, 20.0), janus_p=(0.0, 0.05, 0.2),
           speed_instances=4, speed_images=8, speed_repeats=3, speed_train_epochs=3, speed_train_views=192,
           description="2 CPU cores: accuracy ≤ 30 min, ablation ≤ 60 min, speed ≤ 5 min"),
    Budget("full", "default", _COMMON + (
        "prepare.image_size=256", "generate.image_size=128", "train.image_size=128", "train.epochs=6",
        "merge.finetune_epochs=2"),
           num_train=50, num_test=100, num_views=84, few_shot_k=(7, 20, 50), view_counts=(1, 5, 10, 20, 84),
           instance_counts=(1, 20, 50, 100, 150), sigma_azimuth_deg=(0.0, 5.0, 10.0, 20.0), janus_p=(0.0, 0.05, 0.2),
           speed_instances=12, speed_images=20, speed_repeats=5, speed_train_epochs=4, speed_train_views=1008,
           equal_steps=False,
           description="the paper's counts at the README model size (128 px, d = 128, 642 vertices, 6 epochs, "
                       "few-shot and supervised at the same epochs); hours on a CPU, meant for a GPU"),
]}


def get_budget(name: str) -> Budget:
    if name not in BUDGETS:
        from stages.base import ConfigError

        raise ConfigError(f"--budget {name!r}: choose from {', '.join(BUDGETS)}")
    return BUDGETS[name]


# --------------------------------------------------------------------------------------- variant workspaces
def _fingerprints() -> dict[str, str]:
    from stages.base import STAGE_NAMES
    from stages.registry import code_fingerprint

    return {name: code_fingerprint(name) for name in STAGE_NAMES}


def stage_keys(params: dict[str, Any], fingerprints: dict[str, str] | None = None) -> dict[str, str]:
    """{stage: key} from params: a stage's key covers its params sections and code and those of every stage
    before it, so two workspaces with the same key for a stage hold the same outputs up to that stage.
    (ChainRunner keys train and merge by the content of their inputs instead, see ``ChainRunner._key``.)"""
    from stages.base import STAGE_NAMES
    from stages.registry import REGISTRY

    fingerprints = fingerprints or _fingerprints()
    h = hashlib.sha256()
    keys = {}
    for name in STAGE_NAMES:
        sections = {s: params.get(s) for s in REGISTRY[name].params}
        h.update(name.encode() + b"\0" + json.dumps(sections, sort_keys=True, default=str).encode() + b"\0"
                 + fingerprints[name].encode() + b"\0")
        keys[name] = h.copy().hexdigest()[:20]
    return keys


def _link_or_copy(src: str, dst: str) -> None:
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def _stage_paths(root: Path, stage: str) -> list[Path]:
    """What a stage writes in a workspace (evaluate also writes artifacts/metrics.json and artifacts/plots/)."""
    paths = [root / "artifacts" / stage]
    if stage == "evaluate":
        paths += [root / "artifacts" / "metrics.json", root / "artifacts" / "plots"]
    return paths


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()


@dataclass
class VariantRun:
    """A variant workspace after its chain ran: what was reused and how long each stage took (seconds)."""

    name: str
    root: Path
    params: dict[str, Any]
    keys: dict[str, str]
    seconds: dict[str, float] = field(default_factory=dict)
    reused: dict[str, str] = field(default_factory=dict)  # stage → 'kept' | donor variant name

    @property
    def workspace(self):
        from stages.base import Workspace

        return Workspace(self.root)


class ChainRunner:
    """Runs the stage chain in the variant workspaces of one suite, reusing finished upstream stages."""

    def __init__(self, suite_dir: Path, say: Callable[[str], None] = print, fresh: bool = False):
        self.suite_dir = Path(suite_dir)
        self.say = say
        self.fingerprints = _fingerprints()
        if fresh and self.suite_dir.exists():
            shutil.rmtree(self.suite_dir)
        self.suite_dir.mkdir(parents=True, exist_ok=True)
        self.index: dict[tuple[str, str], Path] = {}
        for state_file in sorted(self.suite_dir.glob(f"*/{STATE_FILE}")):
            state = self._read_state(state_file.parent)
            for stage, key in state.get("keys", {}).items():
                if (state_file.parent / "artifacts" / stage / "manifest.json").is_file():
                    self.index.setdefault((stage, key), state_file.parent)

    @staticmethod
    def _read_state(root: Path) -> dict[str, Any]:
        try:
            state = json.loads((root / STATE_FILE).read_text())
        except (OSError, ValueError):
            return {"keys": {}, "linked": [], "seconds": {}}
        return state if isinstance(state, dict) else {"keys": {}, "linked": [], "seconds": {}}

    @staticmethod
    def _write_state(root: Path, state: dict[str, Any]) -> None:
        from schemas.io import atomic_write_text

        atomic_write_text(root / STATE_FILE, json.dumps(state, indent=2, sort_keys=True))

    def _done(self, root: Path, state: dict, stage: str, key: str) -> bool:
        return state.get("keys", {}).get(stage) == key and (root / "artifacts" / stage / "manifest.json").is_file()

    def _key(self, stage: str, params: dict[str, Any], param_keys: dict[str, str], root: Path,
             keys: dict[str, str]) -> str:
        """The stage's key: param-based (stage_keys), except train and merge, which read only the superres
        view sets: their keys hash those files' contents with the base/train/merge params, so variants that
        differ only in their test split (e.g. another test-shape folder) share their trained models."""
        if stage not in CONTENT_KEYED:
            return param_keys[stage]
        h = hashlib.sha256()
        if stage == "train":
            h.update(_views_digest(root).encode())
        else:
            h.update(keys["train"].encode())
        sections = {s: params.get(s) for s in ("base", "train", "merge")}
        h.update(json.dumps(sections, sort_keys=True, default=str).encode() + self.fingerprints[stage].encode())
        return f"c{h.hexdigest()[:19]}"

    def _link(self, donor: Path, root: Path, stage: str) -> None:
        for src in _stage_paths(donor, stage):
            dst = root / src.relative_to(donor)
            _remove(dst)
            if src.is_dir():
                shutil.copytree(src, dst, copy_function=_link_or_copy)
            elif src.exists():
                dst.parent.mkdir(parents=True, exist_ok=True)
                _link_or_copy(str(src), str(dst))

    def run(self, name: str, preset: str, sets: list[str], stop: str = "evaluate") -> VariantRun:
        """Run (or resume) variant ``name``: params = ``preset`` ← ``sets``; stages up to ``stop``. Stage by stage:
        kept when this workspace already holds it with the same key, hard-linked from another variant that
        does, run otherwise (a stage linked earlier is deleted first: files shared with a donor are never
        written)."""
        from pipeline.params import PARAMS_FILE, resolve_params, write_params
        from stages.base import STAGE_NAMES, Workspace
        from stages.registry import stage_module

        params = resolve_params(preset, sets)
        param_keys = stage_keys(params, self.fingerprints)
        root = self.suite_dir / name
        root.mkdir(parents=True, exist_ok=True)
        write_params(root / PARAMS_FILE, params, preset, sets)
        state = self._read_state(root)
        for entry, empty in (("keys", {}), ("linked", []), ("seconds", {})):
            state.setdefault(entry, empty)
        run = VariantRun(name, root, params, {})
        ws = Workspace(root)
        for stage in STAGE_NAMES[:STAGE_NAMES.index(stop) + 1]:
            key = self._key(stage, params, param_keys, root, run.keys)
            run.keys[stage] = key
            if self._done(root, state, stage, key):
                run.reused[stage] = "kept"
                run.seconds[stage] = float(state["seconds"].get(stage, 0.0))
                continue
            donor = self.index.get((stage, key))
            if donor is not None and donor.resolve() != root.resolve():
                donor_state = self._read_state(donor)
                if self._done(donor, donor_state, stage, key):
                    self._link(donor, root, stage)
                    state["keys"][stage] = key
                    state["seconds"][stage] = float(donor_state.get("seconds", {}).get(stage, 0.0))
                    if stage not in state["linked"]:
                        state["linked"].append(stage)
                    self._write_state(root, state)
                    run.reused[stage] = donor.name
                    run.seconds[stage] = 0.0
                    continue
            for later in STAGE_NAMES[STAGE_NAMES.index(stage):]:
                state["keys"].pop(later, None)
            if stage in state["linked"]:  # never write into files shared with the donor
                for path in _stage_paths(root, stage):
                    _remove(path)
                state["linked"].remove(stage)
            self._write_state(root, state)
            t0 = time.time()
            manifest = stage_module(stage).run(params, ws)
            seconds = round(time.time() - t0, 2)
            state["keys"][stage] = key
            state["seconds"][stage] = seconds
            self._write_state(root, state)
            self.index[(stage, key)] = root
            run.seconds[stage] = seconds
            self.say(f"  {name}: {stage} {seconds:.1f} s {getattr(manifest, 'counts', {})}")
        if run.reused:
            kept = [s for s, how in run.reused.items() if how == "kept"]
            linked = sorted({how for how in run.reused.values() if how != "kept"})
            self.say(f"  {name}: reused {', '.join(run.reused)}"
                     + (f" (kept {len(kept)})" if kept else "") + (f" (from {', '.join(linked)})" if linked else ""))
        return run


CONTENT_KEYED = ("train", "merge")


def _views_digest(root: Path) -> str:
    """sha256 over the superres view table and every view-set file it names (what train and merge read)."""
    from schemas.generate import ViewRow
    from schemas.io import file_sha256
    from schemas.parquet import read_rows

    table = root / "artifacts" / "superres" / "views.parquet"
    h = hashlib.sha256(file_sha256(table).encode())
    for rel in sorted({r.path for r in read_rows(table, ViewRow)}):
        h.update(rel.encode() + b"\0" + file_sha256(root / rel).encode())
    return h.hexdigest()


# ------------------------------------------------------------------------------------------------ protocols
def _file_digest(*relative: str) -> str:
    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for rel in relative:
        path = root / rel
        h.update(rel.encode() + (path.read_bytes() if path.is_file() else b"missing"))
    return h.hexdigest()


def protocol_metrics(run: VariantRun, kind: str, settings, bench_holder: dict) -> dict[str, Any]:
    """Few-shot or supervised protocol of a variant workspace, reusing its earlier result when nothing changed.
    Returns {"metrics": ProtocolMetrics dict, "seconds": {...}, "info": {...}}."""
    from stages import protocols as P

    protocol = f"{'few_shot' if kind == 'few_shot' else 'supervised'}_{settings.k}"
    key = hashlib.sha256(json.dumps({"keys": run.keys, "settings": settings.model_dump(mode="json"),
                                     "code": _file_digest("stages/protocols.py", "stages/merge.py")},
                                    sort_keys=True).encode()).hexdigest()[:20]
    path = run.root / "artifacts" / P.PROTOCOLS_DIR / protocol / "metrics.json"
    with contextlib.suppress(OSError, ValueError, KeyError):
        cached = json.loads(path.read_text())
        if cached["settings"].get("bench_key") == key:
            cached["seconds"]["reused"] = 1
            return cached
    if "bench" not in bench_holder:
        bench_holder["bench"] = P.TestBench(run.workspace, run.params)
    fn = P.run_few_shot if kind == "few_shot" else P.run_supervised
    outcome = fn(run.workspace, run.params, settings, bench_holder["bench"], write=False)
    P.write_outcome(run.workspace, protocol, outcome, settings.model_dump(mode="json") | {"bench_key": key})
    return {"metrics": outcome.metrics.model_dump(mode="json"), "seconds": outcome.seconds, "info": outcome.info}


def _chain_metrics(run: VariantRun) -> dict[str, dict]:
    data = json.loads((run.root / "artifacts" / "metrics.json").read_text())
    return {r["protocol"]: r | {"seconds_per_image": data.get("seconds_per_image")} for r in data["results"]}


def _row(base: dict[str, Any], metrics: dict[str, Any] | None, **extra) -> dict[str, Any]:
    row = dict(base) | extra
    if metrics is not None:
        for key in ("protocol", "count", "median_deg", "acc10", "acc30", "acc30_top3"):
            if key in metrics:
                row[key] = metrics[key]
        for key in ("acc30_over_aligners", "acc30_oracle_alignment"):
            if metrics.get(key) is not None:
                row[key] = metrics[key]
    return row


# -------------------------------------------------------------------------------------------- data settings
@dataclass(frozen=True)
class DataSetting:
    """One row group of the accuracy table: a category, its train and test shapes, a background."""

    category: str
    background: str
    train_shapes: str = "procedural"
    test_shapes: str = "procedural"

    @property
    def label(self) -> str:
        def short(spec: str) -> str:
            if spec == "procedural":
                return "procedural"
            parts = Path(spec).expanduser().resolve().parts
            return "_".join(parts[-2:]) if len(parts) >= 2 else parts[-1]

        test = "" if self.test_shapes == "procedural" else f"-test_{short(self.test_shapes)}"
        train = "" if self.train_shapes == "procedural" else f"-train_{short(self.train_shapes)}"
        return f"{self.category}{train}{test}-{self.background}"

    def sets(self) -> list[str]:
        segment = "grabcut" if self.background == "clutter" else "threshold"
        return [f"base.category={self.category}", f"prepare.background={self.background}",
                f"prepare.test_background={self.background}", f"segment.backend={segment}",
                f"prepare.train_shapes={_yaml_str(self.train_shapes)}",
                f"prepare.test_shapes={_yaml_str(self.test_shapes)}"]

    def describe(self) -> dict[str, str]:
        return {"category": self.category, "background": self.background, "train_shapes": self.train_shapes,
                "test_shapes": self.test_shapes, "setting": self.label}


def _yaml_str(text: str) -> str:
    return json.dumps(str(text))  # a JSON string is a YAML string: paths with ':' or spaces stay strings


def parse_shape_folder(spec: str) -> tuple[str, str]:
    """'DIR' (category = the folder's name, e.g. .../pascal3d/car) or 'CATEGORY=DIR' → (category, absolute DIR)."""
    from stages.base import ConfigError

    category, sep, folder = spec.partition("=")
    if not sep:
        category, folder = Path(spec).expanduser().name, spec
    path = Path(folder).expanduser().resolve()
    if category not in CATEGORIES:
        raise ConfigError(f"--test-shapes/--train-shapes {spec!r}: category {category!r} unknown (the folder's name "
                          f"must be one of {', '.join(CATEGORIES)}, or give CATEGORY=DIR)")
    if not path.is_dir():
        raise ConfigError(f"--test-shapes/--train-shapes {spec!r}: {path} is not a folder")
    return category, str(path)


def _split_list(text: str, allowed: Iterable[str] | None, what: str) -> list[str]:
    from stages.base import ConfigError

    items = [t.strip() for t in text.split(",") if t.strip()]
    if items == ["none"]:
        return []
    if allowed is not None:
        bad = [t for t in items if t not in allowed]
        if bad:
            raise ConfigError(f"{what} {bad}: choose from {', '.join(allowed)}")
    return items


# ------------------------------------------------------------------------------------------------ reports
def _machine() -> dict[str, Any]:
    import torch

    info = {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
            "cpus": os.cpu_count(), "torch": torch.__version__, "torch_threads": torch.get_num_threads(),
            "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", ""), "python": platform.python_version()}
    with contextlib.suppress(OSError):
        info["load_average"] = [round(x, 2) for x in os.getloadavg()]
    if torch.cuda.is_available():
        info["cuda_device"] = torch.cuda.get_device_name(0)
    with contextlib.suppress(OSError, ValueError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                info["cpu_model"] = line.split(":", 1)[1].strip()
                break
    return info


def _fmt(value, digits: int = 2, pct: bool = False) -> str:
    if value is None:
        return "–"
    if isinstance(value, float) and value != value:  # NaN
        return "–"
    return f"{value:.{digits}f}"


def _mean_over_aligners(row: dict | None) -> float | None:
    """Acc30 averaged over every choice of the zero-annotation aligner image (None for other protocols)."""
    over = (row or {}).get("acc30_over_aligners")
    return over[0] if over else None


def _cell(row: dict | None) -> str:
    if row is None:
        return "–"
    if "error" in row:
        return "error"
    text = f"{_fmt(row.get('median_deg'), 1)} / {_fmt(row.get('acc10'))} / {_fmt(row.get('acc30'))}"
    mean = _mean_over_aligners(row)
    return text if mean is None else f"{text} ({_fmt(mean)})"


def _header(title: str, result: dict[str, Any]) -> list[str]:
    m = result["machine"]
    load = f", load average {m['load_average']}" if "load_average" in m else ""
    return [f"# {title}", "",
            f"Command: `{result['command']}`  ",
            f"Date: {result['date']}; wall time {result['seconds'] / 60:.1f} min; budget `{result['budget']['name']}` "
            f"({result['budget']['description']})  ",
            f"Machine: {m.get('cpu_model', m['processor'])}, {m['cpus']} CPUs, torch {m['torch']} "
            f"({m['torch_threads']} threads, OMP_WAIT_POLICY={m['omp_wait_policy'] or 'unset'}{load})"
            + (f", GPU {m['cuda_device']}" if "cuda_device" in m else ""), ""]


def _write_result(out: Path, suite: str, result: dict[str, Any], markdown: str, plot: Callable[[Path], None]) -> None:
    from schemas.io import atomic_write_text

    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / f"{suite}.json", json.dumps(result, indent=2, default=_json_default))
    atomic_write_text(out / f"{suite}.md", markdown)
    try:
        plot(out / f"{suite}.png")
    except Exception as exc:  # a plot must never lose the numbers
        console.print(f"[yellow]warning: {escape(suite)}.png not written ({escape(str(exc))})[/yellow]")


def _json_default(value):
    import numpy as np

    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    return str(value)


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


# ------------------------------------------------------------------------------------------------- accuracy
METHOD_LABELS = {"ours": "ours (zero-annotation at 1, few-shot at k)", "supervised": "supervised classifier",
                 "upper_bound": "upper bound (true poses, exact views)"}


def run_accuracy(budget: Budget, out: Path, settings: list[DataSetting], ks: list[int], with_supervised: bool = True,
                 fresh: bool = False, say: Callable[[str], None] = print, command: str = "") -> dict[str, Any]:
    from stages.protocols import FewShotSettings, SupervisedSettings

    started = time.time()
    runner = ChainRunner(out / "accuracy", say, fresh=fresh)
    rows: list[dict[str, Any]] = []
    for setting in settings:
        say(f"[{setting.label}]")
        desc = setting.describe()
        common = list(budget.sets) + setting.sets() + [f"prepare.num_test={budget.num_test}",
                                                       f"generate.num_views={budget.num_views}"]
        try:
            zero = runner.run(f"{setting.label}-zero", budget.preset,
                              common + [f"prepare.num_train={budget.num_train}"])
            chain = _chain_metrics(zero)
        except Exception as exc:  # one broken setting must not lose the others
            say(f"  error: {type(exc).__name__}: {exc}")
            rows.append(desc | {"method": "ours", "k": 1, "error": f"{type(exc).__name__}: {exc}"})
            continue
        chain_s = round(sum(zero.seconds.values()), 1)
        rows.append(_row(desc, chain.get("zero_annotation"), method="ours", k=1, instances=budget.num_train,
                         workspace=zero.root.name, seconds=chain_s))
        if "upper_bound" in chain:
            rows.append(_row(desc, chain["upper_bound"], method="upper_bound", k=None, instances=budget.num_train,
                             workspace=zero.root.name))
        holders: dict[str, dict] = {}
        for k in ks:
            num_train = max(budget.num_train, k)
            try:
                run = zero if num_train == budget.num_train else runner.run(
                    f"{setting.label}-n{num_train}", budget.preset, common + [f"prepare.num_train={num_train}"],
                    stop="superres")
            except Exception as exc:
                say(f"  error: {type(exc).__name__}: {exc}")
                for method in ("ours", "supervised"):
                    rows.append(desc | {"method": method, "k": k, "error": f"{type(exc).__name__}: {exc}"})
                continue
            holder = holders.setdefault(run.name, {})
            fs_epochs, sup_epochs = _protocol_epochs(budget, zero.params["train"]["epochs"], num_train, k)
            kinds = [("few_shot", FewShotSettings(k=k, epochs=fs_epochs), "ours")]
            if with_supervised:
                kinds.append(("supervised", SupervisedSettings(k=k, epochs=sup_epochs), "supervised"))
            for kind, protocol_settings, method in kinds:
                try:
                    result = protocol_metrics(run, kind, protocol_settings, holder)
                except Exception as exc:
                    say(f"  error: {kind} {k}: {type(exc).__name__}: {exc}")
                    rows.append(desc | {"method": method, "k": k, "error": f"{type(exc).__name__}: {exc}"})
                    continue
                m = result["metrics"]
                seconds = round(sum(v for name, v in result["seconds"].items() if name != "reused"), 1)
                say(f"  {m['protocol']}: acc30 {m['acc30']:.3f} acc10 {m['acc10']:.3f} median {m['median_deg']:.1f}"
                    f" ({seconds} s{', reused' if result['seconds'].get('reused') else ''})")
                rows.append(_row(desc, m, method=method, k=k, instances=num_train, workspace=run.root.name,
                                 seconds=seconds, info=result.get("info")))
    result = {"suite": "accuracy", "command": command, "date": _dt.date.today().isoformat(),
              "seconds": round(time.time() - started, 1), "budget": asdict(budget), "machine": _machine(),
              "few_shot_k": ks, "rows": rows,
              "notes": _accuracy_notes(budget)}
    _write_result(out, "accuracy", result, accuracy_markdown(result), lambda p: accuracy_png(result, p))
    return result


def _protocol_epochs(budget: Budget, epochs: int, num_train: int, k: int) -> tuple[int | None, int | None]:
    """(few-shot, supervised) epochs: with ``budget.equal_steps`` as many training images as the zero-annotation
    model (budget.num_train view sets × epochs); otherwise None (train.epochs)."""
    if not budget.equal_steps:
        return None, None
    seen = budget.num_train * epochs
    return max(1, round(seen / num_train)), max(1, round(seen / k))


def _accuracy_notes(budget: Budget) -> list[str]:
    return [
        f"Training: {budget.num_train} unannotated instances (one image each), {budget.num_views} emulated views "
        f"each; test: {budget.num_test} held-out images per setting (other shapes), known centre and scale.",
        "k = 1: zero-annotation (no pose annotation in training; one annotated test image, drawn by the seed, "
        "aligns the frame and is not scored; 'All rows' adds Acc30 over every choice of that image and with the "
        "least-squares alignment, evaluate's diagnostics). k > 1: few-shot, the first k training images "
        "annotated; prepare.num_train = max(instances, k), the rest stay unannotated and are merged into the "
        "annotated anchor mesh (stages/protocols.py).",
        "Supervised: a pose classifier (the encoder's backbone, pooled, linear azimuth/elevation/θ heads) trained "
        "from scratch on the same k annotated view sets with their orbit poses.",
        ("Training length: every model (zero-annotation, few-shot, supervised) sees the same number of training "
         "images (epochs scaled by the size of its training set)." if budget.equal_steps else
         "Training length: the same epochs for every model (more annotated sets, more steps)."),
        "Upper bound: the same training code on exact (noise-free) views with true poses, measured in the same run.",
        "Clutter: training and test photos on clutter backgrounds, training images segmented by GrabCut; the "
        "generated views are on white.",
    ]


def accuracy_markdown(result: dict[str, Any]) -> str:
    rows = result["rows"]
    ks = [1] + [k for k in result["few_shot_k"]]
    lines = _header("pipeline bench accuracy: the paper's Table 1 on our data", result)
    lines += [f"- {n}" for n in result["notes"]] + [""]
    lines += ["Cells: median error ° / Acc10 / Acc30; zero-annotation cells add (Acc30 mean over every choice of the "
              "aligner image): one seed-drawn aligner whose own prediction is wrong turns every other prediction.",
              ""]
    lines += ["| setting | method | " + " | ".join(f"{k} ({'zero-annotation' if k == 1 else 'few-shot'})"
                                                 for k in ks) + " |",
              "|---|---|" + "---|" * len(ks)]
    settings = list(dict.fromkeys(r["setting"] for r in rows))
    for setting in settings:
        mine = [r for r in rows if r["setting"] == setting]
        for method in ("ours", "supervised", "upper_bound"):
            cells = []
            for k in ks:
                if method == "upper_bound":
                    match = next((r for r in mine if r["method"] == method), None)
                elif method == "supervised" and k == 1:
                    match = None
                else:
                    match = next((r for r in mine if r["method"] == method and r.get("k") == k), None)
                cells.append(_cell(match))
            if method != "ours" and all(c == "–" for c in cells):
                continue
            lines.append(f"| {setting} | {METHOD_LABELS[method]} | " + " | ".join(cells) + " |")
    lines += ["", "All rows:", "",
              "| setting | protocol | k | training images | test images | median ° | Acc10 | Acc30 | Acc30 top-3 "
              "| Acc30 mean / min / max over aligners | Acc30 oracle alignment | seconds | workspace |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if "error" in r:
            lines.append(f"| {r['setting']} | {r['method']} | {r.get('k') or '–'} | | | error: {r['error']} | | | "
                         "| | | | |")
            continue
        over = r.get("acc30_over_aligners")
        over_text = " / ".join(_fmt(v, 3) for v in over) if over else "–"
        lines.append(f"| {r['setting']} | {r.get('protocol', r['method'])} | {r.get('k') or '–'} | "
                     f"{r.get('instances', '–')} | {r.get('count', '–')} | {_fmt(r.get('median_deg'), 1)} | "
                     f"{_fmt(r.get('acc10'), 3)} | {_fmt(r.get('acc30'), 3)} | {_fmt(r.get('acc30_top3'), 3)} | "
                     f"{over_text} | {_fmt(r.get('acc30_oracle_alignment'), 3)} | "
                     f"{r.get('seconds', '–')} | {r.get('workspace', '')} |")
    return "\n".join(lines) + "\n"


def accuracy_png(result: dict[str, Any], path: Path) -> None:
    import numpy as np

    plt = _pyplot()
    rows = [r for r in result["rows"] if "error" not in r]
    settings = list(dict.fromkeys(r["setting"] for r in result["rows"]))
    ks = result["few_shot_k"]
    series = [("ours", 1, "zero-annotation")] + [("ours", k, f"few-shot {k}") for k in ks] + \
             [("supervised", k, f"supervised {k}") for k in ks] + [("upper_bound", None, "upper bound")]
    fig, axes = plt.subplots(2, 1, figsize=(max(6.0, 1.4 * len(settings) + 3), 6.5), dpi=100, sharex=True)
    width = 0.8 / len(series)
    x = np.arange(len(settings))
    for j, (method, k, label) in enumerate(series):
        for ax, metric in zip(axes, ("acc30", "median_deg"), strict=True):
            values = []
            for s in settings:
                match = next((r for r in rows if r["setting"] == s and r["method"] == method
                              and (method == "upper_bound" or r.get("k") == k)), None)
                values.append(match[metric] if match else np.nan)
            ax.bar(x + (j - (len(series) - 1) / 2) * width, values, width, label=label)
    axes[0].set_ylabel("Acc30")
    axes[0].set_ylim(0, 1)
    axes[1].set_ylabel("median error (°)")
    axes[1].set_xticks(x, settings, rotation=20, ha="right", fontsize=8)
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, fontsize=7, ncol=4, loc="upper center")
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.035 * (-(-len(series) // 4)) - 0.01))
    fig.savefig(path)
    plt.close(fig)


# ------------------------------------------------------------------------------------------------- ablation
ABLATION_TABLES = ("views", "instances", "noise")


def ablation_variants(budget: Budget, tables: list[str]) -> list[dict[str, Any]]:
    """[{table, variable, value, name, sets, upper_bound}] of the ablation; the base variant (the budget's views,
    instances and the default noise) carries the noise table's upper bound."""
    out = []
    base_noise = (10.0, 0.05)  # the emulator's defaults (stages/generate.py)

    def add(table, variable, value, views, instances, sigma, janus, upper_bound=True):
        name = f"v{views}-n{instances}-saz{sigma:g}-j{janus:g}"
        sets = [f"generate.num_views={views}", f"prepare.num_train={instances}",
                f"generate.sigma_azimuth_deg={sigma}", f"generate.janus_p={janus}"]
        if views == 1:  # merge's fine-tune fails on a single merged view (< 2 views per batch): skip it
            sets.append("merge.finetune_epochs=0")
        if not upper_bound:
            sets.append("evaluate.protocols=[zero_annotation]")
            name += "-noub"
        out.append({"table": table, "variable": variable, "value": value, "name": name, "sets": sets})

    if "views" in tables:
        for v in budget.view_counts:
            add("views", "views per object", v, v, budget.num_train, *base_noise)
    if "instances" in tables:
        for n in budget.instance_counts:
            add("instances", "unannotated instances", n, budget.num_views, n, *base_noise)
    if "noise" in tables:
        # the upper bound does not depend on the emulator's noise: measured once, in the default-noise variant
        for s in budget.sigma_azimuth_deg:
            add("noise", "sigma_azimuth_deg", s, budget.num_views, budget.num_train, s, base_noise[1],
                upper_bound=(s, base_noise[1]) == base_noise)
        for p in budget.janus_p:  # the default-noise variant has the same name (and params) as above: reused
            add("noise", "janus_p", p, budget.num_views, budget.num_train, base_noise[0], p,
                upper_bound=(base_noise[0], p) == base_noise)
    return out


def run_ablation(budget: Budget, out: Path, tables: list[str], category: str = "car", background: str = "white",
                 fresh: bool = False, say: Callable[[str], None] = print, command: str = "") -> dict[str, Any]:
    started = time.time()
    runner = ChainRunner(out / "ablation", say, fresh=fresh)
    setting = DataSetting(category, background)
    common = list(budget.sets) + setting.sets() + [f"prepare.num_test={budget.num_test}"]
    rows: list[dict[str, Any]] = []
    for variant in ablation_variants(budget, tables):
        say(f"[{variant['table']}: {variant['variable']} = {variant['value']}]")
        base = setting.describe() | {"table": variant["table"], "variable": variant["variable"],
                                     "value": variant["value"]}
        try:
            run = runner.run(variant["name"], budget.preset, common + variant["sets"])
            chain = _chain_metrics(run)
        except Exception as exc:
            say(f"  error: {type(exc).__name__}: {exc}")
            rows.append(base | {"method": "ours", "error": f"{type(exc).__name__}: {exc}"})
            continue
        seconds = round(sum(run.seconds.values()), 1)
        za = chain.get("zero_annotation")
        if za:
            say(f"  zero-annotation: acc30 {za['acc30']:.3f} acc10 {za['acc10']:.3f} median {za['median_deg']:.1f}")
        rows.append(_row(base, za, method="ours", workspace=run.root.name, seconds=seconds))
        if "upper_bound" in chain:
            rows.append(_row(base, chain["upper_bound"], method="upper_bound", workspace=run.root.name))
    result = {"suite": "ablation", "command": command, "date": _dt.date.today().isoformat(),
              "seconds": round(time.time() - started, 1), "budget": asdict(budget), "machine": _machine(),
              "category": category, "background": background, "tables": tables, "rows": rows,
              "notes": [f"Zero-annotation on {category} ({background} background), {budget.num_test} test images. "
                        f"Unless varied: {budget.num_train} instances, {budget.num_views} views per instance, "
                        "σ_az 10°, σ_el 5°, Janus p 0.05.",
                        "The upper bound (exact views, true poses) is measured in the same run; it does not depend "
                        "on the emulator's noise, so the noise table measures it once (default noise).",
                        "1 view per object: merge's fine-tune is off (it cannot train on a single merged view)."]}
    _write_result(out, "ablation", result, ablation_markdown(result), lambda p: ablation_png(result, p))
    return result


_TABLE_TITLES = {("views", "views per object"): "Table 3: views per object",
                 ("instances", "unannotated instances"): "Table 4: unannotated instances",
                 ("noise", "sigma_azimuth_deg"): "Emulator noise: σ_az (°)",
                 ("noise", "janus_p"): "Emulator noise: Janus p"}


def ablation_markdown(result: dict[str, Any]) -> str:
    lines = _header("pipeline bench ablation: the paper's Tables 3 and 4, and emulator noise", result)
    lines += [f"- {n}" for n in result["notes"]] + [""]
    groups = list(dict.fromkeys((r["table"], r["variable"]) for r in result["rows"]))
    for group in groups:
        mine = [r for r in result["rows"] if (r["table"], r["variable"]) == group]
        lines += [f"## {_TABLE_TITLES.get(group, group[1])}", "",
                  f"| {group[1]} | zero-annotation median ° | Acc10 | Acc30 | Acc30 mean over aligners "
                  "| upper bound median ° | Acc10 | Acc30 | seconds |", "|---|---|---|---|---|---|---|---|---|"]
        for value in dict.fromkeys(r["value"] for r in mine):
            za = next((r for r in mine if r["value"] == value and r["method"] == "ours"), None)
            ub = next((r for r in mine if r["value"] == value and r["method"] == "upper_bound"), None)
            if za is not None and "error" in za:
                lines.append(f"| {value} | error: {za['error']} | | | | | | | |")
                continue
            lines.append(f"| {value} | {_fmt((za or {}).get('median_deg'), 1)} | {_fmt((za or {}).get('acc10'), 3)} "
                         f"| {_fmt((za or {}).get('acc30'), 3)} | {_fmt(_mean_over_aligners(za), 3)} "
                         f"| {_fmt((ub or {}).get('median_deg'), 1)} | "
                         f"{_fmt((ub or {}).get('acc10'), 3)} | {_fmt((ub or {}).get('acc30'), 3)} | "
                         f"{(za or {}).get('seconds', '–')} |")
        lines.append("")
    return "\n".join(lines) + "\n"


def ablation_png(result: dict[str, Any], path: Path) -> None:
    plt = _pyplot()
    groups = list(dict.fromkeys((r["table"], r["variable"]) for r in result["rows"]))
    cols = max(1, min(2, len(groups)))
    rows_n = -(-len(groups) // cols) if groups else 1
    fig, axes = plt.subplots(rows_n, cols, figsize=(5 * cols, 3.4 * rows_n), dpi=100, squeeze=False)
    for ax, group in zip(axes.ravel(), groups, strict=False):
        mine = [r for r in result["rows"] if (r["table"], r["variable"]) == group and "error" not in r]
        for method, style in (("ours", "-o"), ("upper_bound", "--s")):
            pts = sorted((r["value"], r) for r in mine if r["method"] == method)
            if not pts:
                continue
            xs = [p[0] for p in pts]
            for metric, colour in (("acc30", "C0"), ("acc10", "C1")):
                ax.plot(xs, [p[1][metric] for p in pts], style, color=colour,
                        label=f"{'zero-annotation' if method == 'ours' else 'upper bound'} {metric}")
            means = [_mean_over_aligners(p[1]) for p in pts]
            if method == "ours" and all(m is not None for m in means):
                ax.plot(xs, means, ":^", color="C2", label="zero-annotation acc30, mean over aligners")
        if group[0] in ("views", "instances"):
            ax.set_xscale("symlog", linthresh=1)
        ax.set_title(_TABLE_TITLES.get(group, group[1]), fontsize=9)
        ax.set_xlabel(group[1])
        ax.set_ylim(0, 1.02)
        ax.legend(fontsize=7)
    for ax in axes.ravel()[len(groups):]:
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


# ---------------------------------------------------------------------------------------------------- speed
def _spread(values: list[float]) -> dict[str, float]:
    import numpy as np

    v = np.asarray(values, float)
    if v.size == 0:
        return {"n": 0}
    q = np.percentile(v, [25, 75])
    return {"median": float(np.median(v)), "p25": float(q[0]), "p75": float(q[1]), "min": float(v.min()),
            "max": float(v.max()), "n": int(v.size)}


def _benchmark_script(name: str):
    """benchmarks/<name>.py of the source tree, imported by path (None when not in a checkout)."""
    path = Path(__file__).resolve().parents[1] / "benchmarks" / f"{name}.py"
    if not path.is_file():
        return None
    spec = importlib.util.spec_from_file_location(f"_pipeline_bench_{name}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _run_script(name: str, args: list[str]) -> dict[str, Any] | None:
    """Run benchmarks/<name>.py's main() with ``args`` and return the JSON it writes."""
    module = _benchmark_script(name)
    if module is None:
        return None
    with tempfile.TemporaryDirectory() as tmp:
        target = Path(tmp) / "result.json"
        argv = sys.argv
        sys.argv = [f"{name}.py", *args, "--json", str(target)]
        try:
            with contextlib.redirect_stdout(sys.stderr):
                if name == "bench_sampler":
                    module.main(sys.argv[1:])
                else:
                    module.main()
        finally:
            sys.argv = argv
        return json.loads(target.read_text())


def _load_model(root: Path):
    """(encoder, category mesh arrays, camera) of a workspace's merge stage."""
    from meshpose.model.camera import VirtualCamera
    from schemas.merge import CATEGORY_MESH_NPZ
    from schemas.npz import read_npz
    from stages.checkpoints import load_encoder

    encoder, settings = load_encoder(root / "artifacts" / "merge" / "encoder.pt")
    mesh = read_npz(root / "artifacts" / "merge" / "category_mesh.npz", CATEGORY_MESH_NPZ)
    camera = VirtualCamera(image_size=settings["image_size"], focal_px=settings["focal_px"],
                           distance=settings["distance"], feature_stride=settings["stride"])
    return encoder, mesh, camera


def run_speed(budget: Budget, out: Path, workspace: Path | None = None, fresh: bool = False,
              say: Callable[[str], None] = print, command: str = "") -> dict[str, Any]:
    import numpy as np
    import torch

    from meshpose.geometry.pose import geodesic_distance
    from meshpose.metrics import oracle_alignment, rotation_errors_deg
    from pipeline.params import PARAMS_FILE, load_params, validate
    from stages.base import Workspace
    from stages.evaluate import Config as EvaluateSection
    from stages.evaluate import PoseEstimatorRun, crop_test_images, load_test_set

    started = time.time()
    if workspace is None:
        runner = ChainRunner(out / "speed", say, fresh=fresh)
        model_run = runner.run("model", budget.preset, list(budget.sets) + [
            f"prepare.num_train={budget.speed_instances}", f"prepare.num_test={budget.speed_images}",
            f"generate.num_views={budget.num_views}"], stop="merge")
        root, params = model_run.root, model_run.params
    else:
        root = Path(workspace).expanduser().resolve()
        params = validate(load_params(root / PARAMS_FILE))
    ws = Workspace(root)
    encoder, mesh, camera = _load_model(root)
    tests = load_test_set(ws, budget.speed_images)
    crops = crop_test_images(tests, camera)
    eval_cfg = EvaluateSection.from_params(params)
    results: dict[str, Any] = {}

    # --- pose inference, fast vs reference, same model and images
    say("pose inference: fast mode vs the NeMo-style reference")
    t0 = time.perf_counter()
    fast = PoseEstimatorRun(eval_cfg.model_copy(update={"mode": "fast"}), camera, mesh["vertices"], mesh["faces"])
    grid_s = time.perf_counter() - t0
    features = mesh["features"]

    def reference(crop: np.ndarray) -> list:
        # meshpose's NeMo-style path directly (stages.evaluate's 'reference' mode passes a top_k it does not take)
        from meshpose.model.pose_reference import estimate_pose_reference
        from meshpose.model.trainer import extract_features

        fmap = extract_features(encoder, crop[None])[0]
        return estimate_pose_reference(fmap, mesh["vertices"], mesh["faces"], torch.as_tensor(features), camera,
                                       steps=budget.speed_reference_steps)
    fast.estimate_all(encoder, features, crops[:1])  # warm-up (allocators, thread pools)
    fast_t, ref_t, fast_R, ref_R = [], [], [], []
    for i in range(len(crops)):
        for _ in range(budget.speed_repeats):
            t = time.perf_counter()
            hyps = fast.estimate_all(encoder, features, crops[i:i + 1])
            fast_t.append(time.perf_counter() - t)
        fast_R.append(np.asarray(hyps[0][0].rotation))
        t = time.perf_counter()
        hyps = reference(crops[i])
        ref_t.append(time.perf_counter() - t)
        ref_R.append(np.asarray(hyps[0].rotation))
    fast_R, ref_R = np.stack(fast_R), np.stack(ref_R)
    R_gt = tests["R_gt"]
    agree = np.degrees(geodesic_distance(fast_R, ref_R))
    fast_err = rotation_errors_deg(fast_R @ oracle_alignment(fast_R, R_gt), R_gt)
    ref_err = rotation_errors_deg(ref_R @ oracle_alignment(ref_R, R_gt), R_gt)
    f_s, r_s = _spread(fast_t), _spread(ref_t)
    results["pose_inference"] = {
        "fast_s_per_image": f_s, "reference_s_per_image": r_s,
        "fast_images_per_s": 1.0 / f_s["median"], "reference_images_per_s": 1.0 / r_s["median"],
        "speed_ratio": r_s["median"] / f_s["median"], "grid_build_s": grid_s,
        "grid_poses": int(fast.grid.num_poses) if fast.grid is not None else None,
        "images": len(crops), "fast_repeats": budget.speed_repeats, "reference_repeats": 1,
        "reference_steps": budget.speed_reference_steps, "fast_refine_steps": eval_cfg.refine_steps,
        "top1_agreement_deg": _spread(agree.tolist()),
        "acc30_oracle_alignment": {"fast": float(np.mean(fast_err < 30)), "reference": float(np.mean(ref_err < 30))},
        "model": {"image_size": camera.image_size, "feature_stride": camera.feature_stride,
                  "vertices": int(len(mesh["vertices"])), "d": int(features.shape[-1])},
        "includes": "feature extraction (one encoder pass) + pose search, per image"}
    say(f"  fast {f_s['median']:.3f} s/image, reference {r_s['median']:.3f} s/image: "
        f"{results['pose_inference']['speed_ratio']:.1f}x")

    # --- training images/s
    say("training images/s")
    from stages.base import BaseConfig
    from stages.train import Config as TrainSection
    from stages.train import load_calibration, load_view_sets, stack_views, trainer_config

    base = BaseConfig.from_params(params)
    object_ids, by_object = load_view_sets(ws)
    images, mesh_ids, rotations = stack_views(ws, object_ids, by_object, load_calibration(ws))
    images, mesh_ids, rotations = (images[:budget.speed_train_views], mesh_ids[:budget.speed_train_views],
                                   rotations[:budget.speed_train_views])
    train_cfg = trainer_config(TrainSection.from_params(params), base, epochs=budget.speed_train_epochs)
    from meshpose.model.trainer import train_neural_meshes

    history = train_neural_meshes(images, mesh_ids, rotations, train_cfg, num_meshes=int(mesh_ids.max()) + 1).history
    rates = [h["images_per_s"] for h in history]
    timed = rates[1:] if len(rates) > 1 else rates
    results["training"] = {"images_per_s": _spread(timed), "warm_up_epoch_images_per_s": rates[0] if rates else None,
                           "epochs": len(rates), "views": int(len(images)), "batch_size": train_cfg.batch_size,
                           "image_size": train_cfg.image_size, "encoder": train_cfg.encoder, "d": train_cfg.d,
                           "icosphere_subdivisions": train_cfg.icosphere_subdivisions,
                           "visibility": train_cfg.visibility}
    say(f"  {results['training']['images_per_s'].get('median', float('nan')):.1f} images/s")

    # --- rasteriser and sampler (benchmarks/ scripts)
    say("rasteriser images/s")
    raster = _run_script("bench_rasterizer", ["--size", str(train_cfg.image_size), "--faces", "1000", "--batch", "32",
                                              "--repeats", str(max(3, budget.speed_repeats * 2))])
    results["rasterizer"] = raster if raster is not None else {"skipped": "benchmarks/ not in this checkout"}
    say("Zero-1-to-3 sampler overhead per step")
    sampler = _run_script("bench_sampler", ["--views", "84", "--steps", "50", "--repeats",
                                            str(max(2, budget.speed_repeats))])
    results["sampler"] = sampler if sampler is not None else {"skipped": "benchmarks/ not in this checkout"}
    result = {"suite": "speed", "command": command, "date": _dt.date.today().isoformat(),
              "seconds": round(time.time() - started, 1), "budget": asdict(budget), "machine": _machine(),
              "model_workspace": str(root), "torch_threads": torch.get_num_threads(), "results": results}
    _write_result(out, "speed", result, speed_markdown(result), lambda p: speed_png(result, p))
    return result


def speed_markdown(result: dict[str, Any]) -> str:
    r = result["results"]
    p, t = r["pose_inference"], r["training"]
    lines = _header("pipeline bench speed", result)
    m = p["model"]
    lines += [f"Model: `{result['model_workspace']}` ({m['image_size']} px, stride {m['feature_stride']}, "
              f"K = {m['vertices']}, d = {m['d']}); each timing: median (p25–p75, min–max) over repeated runs.", "",
              "| what | median | p25–p75 | min–max | n | rate |", "|---|---|---|---|---|---|"]

    def line(what, s, unit, rate):
        return (f"| {what} | {s['median']:.4g} {unit} | {s['p25']:.4g}–{s['p75']:.4g} | {s['min']:.4g}–{s['max']:.4g} "
                f"| {s['n']} | {rate} |")

    lines.append(line(f"pose inference, fast (grid of {p['grid_poses']} poses + {p['fast_refine_steps']} "
                      "refinement steps)",
                      p["fast_s_per_image"], "s/image", f"{p['fast_images_per_s']:.2f} images/s"))
    lines.append(line(f"pose inference, NeMo-style reference (144 starts, {p['reference_steps']} Adam steps, "
                      "rasterised)",
                      p["reference_s_per_image"], "s/image", f"{p['reference_images_per_s']:.2f} images/s"))
    lines.append(f"| speed ratio (reference / fast, medians) | {p['speed_ratio']:.1f}× | | | | |")
    if t["images_per_s"].get("n"):
        lines.append(line(f"training ({t['encoder']}, {t['image_size']} px, d = {t['d']}, batch {t['batch_size']}), "
                          "per epoch after the first", t["images_per_s"], "images/s", ""))
    ras = r["rasterizer"]
    if "images_per_s_median" in ras:
        lines.append(f"| rasteriser ({ras['size']} px, {ras['faces']} faces, batch {ras['batch']}) | "
                     f"{ras['images_per_s_median']:.1f} images/s | | {ras['images_per_s_min']:.1f}–"
                     f"{ras['images_per_s_max']:.1f} | {ras['repeats']} | |")
    sam = r["sampler"]
    if "overhead_ms_per_step" in sam:
        o = sam["overhead_ms_per_step"]
        lines.append(f"| Zero-1-to-3 sampler overhead per step ({sam['views']} views, UNet batch {sam['unet_batch']}, "
                     f"stub sessions) | {o['median']:.3f} ms | p10–p90 {o['p10']:.3f}–{o['p90']:.3f} | "
                     f"{o['min']:.3f}–{o['max']:.3f} | {sam['steps'] * sam['repeats']} | "
                     f"budget {sam['budget_ms']} ms |")
    a = p["acc30_oracle_alignment"]
    lines += ["", f"Same images, same model: top-1 of fast vs reference differ by "
              f"{p['top1_agreement_deg']['median']:.1f}° (median); Acc30 after the least-squares alignment: fast "
              f"{a['fast']:.2f}, reference {a['reference']:.2f}. Pose-grid build (once per model): "
              f"{p['grid_build_s']:.2f} s. Per-image times include the encoder pass."]
    return "\n".join(lines) + "\n"


def speed_png(result: dict[str, Any], path: Path) -> None:
    plt = _pyplot()
    r = result["results"]
    p = r["pose_inference"]
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4), dpi=100)
    names, med, lo, hi = [], [], [], []
    for label, key in (("fast", "fast_s_per_image"), ("reference", "reference_s_per_image")):
        s = p[key]
        names.append(label)
        med.append(s["median"])
        lo.append(s["median"] - s["p25"])
        hi.append(s["p75"] - s["median"])
    axes[0].bar(names, med, yerr=[lo, hi], capsize=4, color=["C0", "C1"])
    axes[0].set_ylabel("s / image (median, p25–p75)")
    axes[0].set_title(f"pose inference: {p['speed_ratio']:.1f}× faster", fontsize=9)
    labels, values = [], []
    if r["training"]["images_per_s"].get("n"):
        labels.append("training")
        values.append(r["training"]["images_per_s"]["median"])
    if "images_per_s_median" in r["rasterizer"]:
        labels.append("rasteriser")
        values.append(r["rasterizer"]["images_per_s_median"])
    labels += ["fast pose", "reference pose"]
    values += [p["fast_images_per_s"], p["reference_images_per_s"]]
    axes[1].bar(labels, values, color="C2")
    axes[1].set_yscale("log")
    axes[1].set_ylabel("images / s (median)")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


# ------------------------------------------------------------------------------------------------ commands
BudgetOpt = Annotated[str, typer.Option("--budget", "-b", metavar="|".join(BUDGETS),
                                        help="run sizes: " + "; ".join(f"{b.name}: {b.description}"
                                                                       for b in BUDGETS.values()))]
OutOpt = Annotated[Path | None, typer.Option("--out", metavar="DIR", file_okay=False,
                                             help="where results and variant workspaces go "
                                                  "(default <workspace>/artifacts/bench)")]
WorkspaceOpt = Annotated[Path, typer.Option("--workspace", "-w", metavar="DIR", file_okay=False,
                                            help="project root whose artifacts/bench/ receives the results")]
FreshOpt = Annotated[bool, typer.Option("--fresh", help="delete the suite's variant workspaces first (no reuse)")]
SetOpt = Annotated[list[str] | None, typer.Option(
    "--set", metavar="SECTION.KEY=VALUE",
    help="override a parameter in every variant, over the budget's own (repeatable; the suite's per-variant "
         "counts still win), e.g. --set train.background_aug=0.5")]


def with_sets(budget: Budget, sets: list[str] | None) -> Budget:
    """The budget with ``sets`` appended to its overrides; unknown keys or bad values fail here, before any run."""
    if not sets:
        return budget
    from pipeline.params import resolve_params

    resolve_params(budget.preset, list(budget.sets) + list(sets))
    return replace(budget, sets=tuple(budget.sets) + tuple(sets))


def _out(out: Path | None, workspace: Path) -> Path:
    return (Path(out) if out is not None else Path(workspace) / "artifacts" / "bench").expanduser().resolve()


def _say(text: str) -> None:
    console.print(escape(text))


def _command(suite: str, options: list[tuple[str, Any]]) -> str:
    parts = ["pipeline bench", suite]
    for flag, value in options:
        if value is None or value is False or value == []:
            continue
        if value is True:
            parts.append(flag)
        elif isinstance(value, list | tuple):
            parts += [f"{flag} {v}" for v in value]
        else:
            parts.append(f"{flag} {value}")
    return " ".join(parts)


def _finish(result: dict[str, Any], out: Path, suite: str) -> None:
    console.print(f"[green]wrote {escape(str(out / suite))}.json, .md, .png[/green] ({result['seconds'] / 60:.1f} min)")
    errors = [r for r in result.get("rows", []) if "error" in r]
    if errors:
        console.print(f"[red]{len(errors)} row(s) failed; see the JSON[/red]")
        raise typer.Exit(1)


@app.command(short_help="Table 1: zero-annotation, few-shot k, supervised baseline, upper bound")
def accuracy(
    budget: BudgetOpt = "default",
    categories: Annotated[str, typer.Option(metavar="LIST", help="procedural categories, comma-separated, or "
                                                                  "'none'")] = ",".join(CATEGORIES),
    backgrounds: Annotated[str, typer.Option(metavar="LIST", help="photo backgrounds of the procedural categories: "
                                                                   "white, clutter (comma-separated)")]
    = ",".join(BACKGROUNDS),
    folder_backgrounds: Annotated[str, typer.Option(metavar="LIST", help="photo backgrounds of the --test-shapes "
                                                                          "settings")] = "white",
    test_shapes: Annotated[list[str] | None, typer.Option(
        "--test-shapes", metavar="DIR", help="also test on this mesh folder (repeatable); its category is the "
                                             "folder's name (e.g. ../shared/cad/pascal3d/car) or CATEGORY=DIR")] = None,
    train_shapes: Annotated[list[str] | None, typer.Option(
        "--train-shapes", metavar="DIR", help="train on this mesh folder instead of the procedural generator, for "
                                              "its category (repeatable; folder name or CATEGORY=DIR)")] = None,
    k: Annotated[str | None, typer.Option("--k", metavar="LIST", help="few-shot k values, comma-separated "
                                                                      "(default: the budget's, 7,20,50)")] = None,
    supervised: Annotated[bool, typer.Option("--supervised/--no-supervised",
                                             help="train the supervised classifier baseline")] = True,
    sets: SetOpt = None,
    out: OutOpt = None,
    fresh: FreshOpt = False,
    workspace: WorkspaceOpt = Path("."),
) -> None:
    """The rows of the paper's Table 1 on our data, per category and background: zero-annotation (1 instance),
    few-shot k, the supervised classifier with the same k annotations, and the upper bound; Med / Acc10 / Acc30."""
    from stages.base import ConfigError

    b = with_sets(get_budget(budget), sets)
    cats = _split_list(categories, CATEGORIES, "--categories")
    bgs = _split_list(backgrounds, BACKGROUNDS, "--backgrounds")
    folder_bgs = _split_list(folder_backgrounds, BACKGROUNDS, "--folder-backgrounds")
    try:
        ks = [int(x) for x in _split_list(k, None, "--k")] if k else list(b.few_shot_k)
    except ValueError:
        raise ConfigError(f"--k {k!r}: expected integers, e.g. 7,20,50") from None
    if any(x < 1 for x in ks):
        raise ConfigError("--k: every k must be ≥ 1")
    trains = dict(parse_shape_folder(s) for s in (train_shapes or []))
    tests = [parse_shape_folder(s) for s in (test_shapes or [])]
    settings = [DataSetting(c, bg, trains.get(c, "procedural")) for c in cats for bg in bgs]
    settings += [DataSetting(c, bg, trains.get(c, "procedural"), folder) for c, folder in tests for bg in folder_bgs]
    for s in settings:
        if s.train_shapes != "procedural" and s.train_shapes == s.test_shapes:
            raise ConfigError(f"{s.label}: train and test shapes are the same folder")
    if not settings:
        raise ConfigError("nothing to run: no --categories and no --test-shapes")
    o = _out(out, workspace)
    command = _command("accuracy", [("--budget", budget), ("--categories", categories if categories != ",".join(
        CATEGORIES) else None), ("--backgrounds", backgrounds if backgrounds != ",".join(BACKGROUNDS) else None),
        ("--folder-backgrounds", folder_backgrounds if folder_backgrounds != "white" else None),
        ("--test-shapes", test_shapes or []), ("--train-shapes", train_shapes or []), ("--k", k),
        ("--no-supervised", not supervised), ("--set", sets or [])])
    result = run_accuracy(b, o, settings, ks, with_supervised=supervised, fresh=fresh, say=_say, command=command)
    _finish(result, o, "accuracy")


@app.command(short_help="Tables 3 and 4 (views, instances) and emulator noise, on one category")
def ablation(
    budget: BudgetOpt = "default",
    tables: Annotated[str, typer.Option(metavar="LIST", help="views, instances, noise (comma-separated)")]
    = ",".join(ABLATION_TABLES),
    category: Annotated[str, typer.Option(metavar="NAME", help=f"category ({', '.join(CATEGORIES)})")] = "car",
    background: Annotated[str, typer.Option(metavar="NAME", help="white or clutter")] = "white",
    sets: SetOpt = None,
    out: OutOpt = None,
    fresh: FreshOpt = False,
    workspace: WorkspaceOpt = Path("."),
) -> None:
    """Zero-annotation accuracy against views per object (Table 3), unannotated instances (Table 4), the
    emulator's azimuth noise and Janus-flip probability; each with its upper bound."""
    chosen = _split_list(tables, ABLATION_TABLES, "--tables")
    _split_list(category, CATEGORIES, "--category")
    _split_list(background, BACKGROUNDS, "--background")
    b = with_sets(get_budget(budget), sets)
    o = _out(out, workspace)
    command = _command("ablation", [("--budget", budget), ("--tables", tables if tables != ",".join(ABLATION_TABLES)
                                                                     else None),
                                    ("--category", category if category != "car" else None),
                                    ("--background", background if background != "white" else None),
                                    ("--set", sets or [])])
    result = run_ablation(b, o, chosen, category, background, fresh=fresh, say=_say, command=command)
    _finish(result, o, "ablation")


@app.command(short_help="pose inference fast vs reference, training, rasteriser, sampler")
def speed(
    budget: BudgetOpt = "default",
    model: Annotated[Path | None, typer.Option(
        "--model", metavar="DIR", file_okay=False, help="a workspace whose chain ran up to merge (its model, views "
                                                        "and test images); default: train a small one")] = None,
    out: OutOpt = None,
    fresh: FreshOpt = False,
    workspace: WorkspaceOpt = Path("."),
) -> None:
    """Per-image pose inference, fast mode vs the NeMo-style reference on the same model and images (ratio and
    images/s), training images/s, rasteriser images/s and the sampler's overhead per step: medians with spread."""
    b = get_budget(budget)
    o = _out(out, workspace)
    command = _command("speed", [("--budget", budget), ("--model", model)])
    result = run_speed(b, o, model, fresh=fresh, say=_say, command=command)
    _finish(result, o, "speed")


if __name__ == "__main__":  # pragma: no cover
    app()

"""The bench's variant workspaces: each variant runs the stages it needs (the code `pipeline run` calls, without
DVC), reusing the stages another variant already ran with the same inputs.

A stage's key covers its own params sections, its code and the keys of its upstream stages (the registry's
graph), so two workspaces with the same key for a stage hold the same outputs for it. train and merge read only
the superres view sets: their keys hash those files' contents instead of the upstream keys, so variants that
differ only in their test split (a ``--test-shapes`` folder) share the trained model. A stage found done in
another variant is hard-linked (copied where links fail) instead of recomputed; a rerun of the same command
resumes (finished stages are kept; ``--fresh`` starts over).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = ["STATE_FILE", "CONTENT_KEYED", "VariantRun", "ChainRunner", "stage_keys", "with_upstream"]

STATE_FILE = "bench_state.json"
CONTENT_KEYED = ("train", "merge")


def _fingerprints() -> dict[str, str]:
    from stages.registry import REGISTRY, code_fingerprint

    return {name: code_fingerprint(name) for name in REGISTRY}


def _own_part(name: str, params: dict[str, Any], fingerprints: dict[str, str]) -> bytes:
    from stages.registry import REGISTRY

    sections = {s: params.get(s) for s in REGISTRY[name].params}
    return (name.encode() + b"\0" + json.dumps(sections, sort_keys=True, default=str).encode() + b"\0"
            + fingerprints[name].encode() + b"\0")


def stage_keys(params: dict[str, Any], fingerprints: dict[str, str] | None = None) -> dict[str, str]:
    """{stage: key} from params alone, every stage of the registry: a stage's key hashes its params sections,
    its code and its upstream stages' keys (ChainRunner keys train and merge by content instead)."""
    from stages.registry import REGISTRY

    fingerprints = fingerprints or _fingerprints()
    keys: dict[str, str] = {}
    for name, spec in REGISTRY.items():  # registry order: upstream first
        h = hashlib.sha256(_own_part(name, params, fingerprints))
        for up in spec.upstream:
            h.update(keys[up].encode())
        keys[name] = h.hexdigest()[:20]
    return keys


def with_upstream(targets: tuple[str, ...]) -> list[str]:
    """The stages ``targets`` need, upstream ones included, in registry order."""
    from stages.registry import REGISTRY

    need, todo = set(), list(targets)
    while todo:
        name = todo.pop()
        if name not in need:
            need.add(name)
            todo += list(REGISTRY[name].upstream)
    return [name for name in REGISTRY if name in need]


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


@dataclass
class VariantRun:
    """A variant workspace after its stages ran: what was reused and how long each stage took (seconds)."""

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
    """Runs stages in the variant workspaces of one suite, reusing finished stages of other variants."""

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
            state = {}
        state = state if isinstance(state, dict) else {}
        for entry, empty in (("keys", {}), ("linked", []), ("seconds", {})):
            state.setdefault(entry, empty)
        return state

    @staticmethod
    def _write_state(root: Path, state: dict[str, Any]) -> None:
        from schemas.io import atomic_write_text

        atomic_write_text(root / STATE_FILE, json.dumps(state, indent=2, sort_keys=True))

    @staticmethod
    def _done(root: Path, state: dict, stage: str, key: str) -> bool:
        return state["keys"].get(stage) == key and (root / "artifacts" / stage / "manifest.json").is_file()

    def _key(self, stage: str, params: dict[str, Any], root: Path, keys: dict[str, str]) -> str:
        from stages.registry import REGISTRY

        h = hashlib.sha256(_own_part(stage, params, self.fingerprints))
        if stage == "train":
            h.update(_views_digest(root).encode())
        elif stage == "merge":
            h.update(keys["train"].encode())
        else:
            for up in REGISTRY[stage].upstream:
                h.update(keys[up].encode())
        return ("c" if stage in CONTENT_KEYED else "") + h.hexdigest()[:19]

    def _link(self, donor: Path, root: Path, stage: str) -> None:
        for src in _stage_paths(donor, stage):
            dst = root / src.relative_to(donor)
            _remove(dst)
            if src.is_dir():
                shutil.copytree(src, dst, copy_function=_link_or_copy)
            elif src.exists():
                dst.parent.mkdir(parents=True, exist_ok=True)
                _link_or_copy(str(src), str(dst))

    def run(self, name: str, preset: str, sets: list[str], stop: str = "evaluate",
            stages: tuple[str, ...] | None = None) -> VariantRun:
        """Run (or resume) variant ``name``: params = ``preset`` ← ``sets``; the stages up to ``stop`` of the default
        graph, or ``stages`` (with their upstream). Stage by stage: kept when this workspace already holds it with
        the same key, hard-linked from another variant that does, run otherwise (a stage linked earlier is deleted
        first: files shared with a donor are never written)."""
        from pipeline.params import PARAMS_FILE, resolve_params, write_params
        from stages.base import STAGE_NAMES, Workspace
        from stages.registry import stage_module

        params = resolve_params(preset, sets)
        root = self.suite_dir / name
        root.mkdir(parents=True, exist_ok=True)
        write_params(root / PARAMS_FILE, params, preset, sets)
        state = self._read_state(root)
        run = VariantRun(name, root, params, {})
        ws = Workspace(root)
        order = with_upstream(stages) if stages else list(STAGE_NAMES[:STAGE_NAMES.index(stop) + 1])
        for stage in order:
            key = self._key(stage, params, root, run.keys)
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
                    state["seconds"][stage] = float(donor_state["seconds"].get(stage, 0.0))
                    if stage not in state["linked"]:
                        state["linked"].append(stage)
                    self._write_state(root, state)
                    run.reused[stage] = donor.name
                    run.seconds[stage] = 0.0
                    continue
            state["keys"].pop(stage, None)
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

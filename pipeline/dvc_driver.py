"""Drive DVC through its Python API, offline: ``Repo.reproduce`` / ``Repo.status`` / ``Repo.init``.

DVC never touches the network here: ``DVC_NO_ANALYTICS=1`` and ``DVC_STUDIO_OFFLINE=1`` are set before dvc
is imported, and every DVC config we create has ``core.analytics false`` and ``core.autostage false``.
A ``pipeline init`` workspace is a git repository (unless ``--no-git``), so DVC's experiments work in it
(``dvc exp run -S train.lr=…``, ``dvc exp show``, ``dvc metrics diff``); the repository root keeps DVC without
git (``no_scm``): its git history is the code's, not the runs'.

The DVC stages run ``pipeline stage <name>``, found first in this interpreter's bin folder; when there is
none (a source checkout that was not pip-installed), a small shim under ``.dvc/tmp/pipeline-bin/`` runs
``python -m pipeline`` with this interpreter and this source tree on PYTHONPATH.
"""

from __future__ import annotations

import contextlib
import os
import shlex
import shutil
import sys
from collections.abc import Iterator
from pathlib import Path

OFFLINE_ENV = {"DVC_NO_ANALYTICS": "1", "DVC_STUDIO_OFFLINE": "1"}
for _key, _value in OFFLINE_ENV.items():
    os.environ[_key] = _value

DVCIGNORE_LINES = (
    "# pipeline: temp files of interrupted atomic writes (schemas.io: hidden, '.' + name), per-run timing,",
    "# and the inspect output",
    "/artifacts/**/.*",
    "/artifacts/*/run_info.json",
    "/artifacts/inspect/",
)


class DvcError(RuntimeError):
    """DVC failed (a stage's command failed, a dependency is missing, ...). The message says what."""


@contextlib.contextmanager
def _environ(updates: dict[str, str]) -> Iterator[None]:
    saved = {k: os.environ.get(k) for k in updates}
    os.environ.update(updates)
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _shim_dir(root: Path) -> Path | None:
    """A folder with a ``pipeline`` executable for DVC's stage commands, or None when this interpreter's
    environment has one (an installed project). Another ``pipeline`` elsewhere on PATH is never used."""
    from pipeline.registry import source_root

    if shutil.which("pipeline", path=str(Path(sys.executable).parent)):
        return None
    shim_dir = root / ".dvc" / "tmp" / "pipeline-bin"
    shim_dir.mkdir(parents=True, exist_ok=True)
    shim = shim_dir / "pipeline"
    src = shlex.quote(str(source_root()))
    text = ("#!/bin/sh\n# written by pipeline.dvc_driver: runs the CLI of this source tree\n"
            f"PYTHONPATH={src}${{PYTHONPATH:+:$PYTHONPATH}} exec {shlex.quote(sys.executable)} -m pipeline \"$@\"\n")
    if not shim.is_file() or shim.read_text() != text:
        shim.write_text(text)
        shim.chmod(0o755)
    return shim_dir


@contextlib.contextmanager
def dvc_env(root: Path) -> Iterator[None]:
    """Inside ``root`` (DVC resolves targets such as ``dvc.yaml`` against the working directory), with the
    offline env vars and a PATH on which ``pipeline`` (the stage commands) is found."""
    dirs = [str(Path(sys.executable).parent)]
    shim = _shim_dir(root)
    if shim is not None:
        dirs.insert(0, str(shim))
    path = os.pathsep.join([*dirs, os.environ.get("PATH", "")])
    with _environ({**OFFLINE_ENV, "PATH": path}), contextlib.chdir(root):
        yield


@contextlib.contextmanager
def _dvc_streams() -> Iterator[None]:
    """Point DVC's log handlers (bound to the streams of the moment dvc was imported) at the current
    sys.stdout/sys.stderr, so its progress lines go where our output goes (and a closed stream never breaks it)."""
    import logging

    import dvc  # noqa: F401  (configures its loggers on import)

    saved = []
    for name in ("dvc", "dvc_objects", "dvc_data"):
        for handler in logging.getLogger(name).handlers:
            if isinstance(handler, logging.StreamHandler):
                stream = sys.stderr if handler.level >= logging.WARNING else sys.stdout
                saved.append((handler, handler.stream))
                handler.stream = stream  # not setStream(): it flushes the old stream, which may be closed
    try:
        yield
    finally:
        for handler, stream in saved:
            if not getattr(stream, "closed", False):
                handler.stream = stream


def is_initialised(root: str | Path) -> bool:
    return (Path(root) / ".dvc").is_dir()


def is_configured(root: str | Path) -> bool:
    """Whether ``.dvc/config`` already turns analytics off."""
    import configparser

    parser = configparser.ConfigParser()
    try:
        parser.read(Path(root) / ".dvc" / "config")
        return parser.get("core", "analytics", fallback="true").strip().lower() in ("false", "0", "no", "off")
    except configparser.Error:
        return False


def configure(root: str | Path) -> None:
    """Repo-level DVC config: analytics, autostage and update checks off (and no git, set by init)."""
    from dvc.repo import Repo

    with Repo(str(root)) as repo, repo.config.edit("repo") as conf:
        conf["core"]["analytics"] = False
        conf["core"]["autostage"] = False
        conf["core"]["check_update"] = False


def ensure_dvcignore(root: Path) -> None:
    _ensure_lines(root / ".dvcignore", DVCIGNORE_LINES)


def _ensure_lines(path: Path, lines: tuple[str, ...]) -> None:
    """Append the ``lines`` a text file lacks."""
    text = path.read_text() if path.is_file() else ""
    missing = [line for line in lines if line not in text.splitlines()]
    if missing:
        sep = "" if not text or text.endswith("\n") else "\n"
        path.write_text(text + sep + "\n".join(missing) + "\n")


GITIGNORE_LINES = (
    "# pipeline: the per-object resume store (kept out of git and of DVC's outputs) and the inspect output",
    "/artifacts/.resume/",
    "/artifacts/inspect/",
)
# The identity of the workspace's commits when git has none configured (git refuses to commit without one).
FALLBACK_IDENTITY = {"user.name": "pipeline workspace", "user.email": "pipeline@example.invalid"}


def init(root: str | Path, git: bool = False) -> bool:
    """DVC in ``root`` when it has no ``.dvc`` yet, then the offline config. With ``git``: ``root`` becomes a git
    repository (``git init`` unless it is one) with DVC's files, params.yaml and dvc.yaml in a first commit;
    without it ``dvc init --no-scm``. Returns whether DVC was initialised now."""
    root = Path(root)
    created = False
    if git and not (root / ".git").exists():
        _git(root, "init", "-q")
    with _environ(OFFLINE_ENV), _dvc_streams(), contextlib.chdir(root):
        if not is_initialised(root):
            from dvc.repo import Repo

            Repo.init(str(root), no_scm=not git).close()
            created = True
        configure(root)
        ensure_dvcignore(root)
    if git:
        _ensure_lines(root / ".gitignore", GITIGNORE_LINES)
        _first_commit(root)
    return created


def _git(root: Path, *args: str, check: bool = True):
    """``git ARGS`` in ``root`` (a CompletedProcess with text output); with ``check``, a failure is a DvcError."""
    import subprocess

    try:
        proc = subprocess.run(["git", *args], cwd=root, capture_output=True, text=True)
    except FileNotFoundError:
        raise DvcError("git is not installed: install it, or make the workspace with `pipeline init --no-git`") \
            from None
    if check and proc.returncode != 0:
        raise DvcError(f"git {' '.join(args)} failed in {root}: {proc.stderr.strip() or proc.stdout.strip()}")
    return proc


def _first_commit(root: Path) -> None:
    """Commit the workspace's set-up files, once (nothing when the repository already has a commit)."""
    if _git(root, "rev-parse", "--verify", "-q", "HEAD", check=False).returncode == 0:
        return
    for key, value in FALLBACK_IDENTITY.items():
        if not _git(root, "config", key, check=False).stdout.strip():
            _git(root, "config", key, value)
    files = [f for f in (".gitignore", ".dvcignore", ".dvc/config", ".dvc/.gitignore", "params.yaml", "dvc.yaml")
             if (root / f).is_file()]
    _git(root, "add", "--", *files)
    _git(root, "commit", "-q", "-m", "pipeline init: params.yaml, dvc.yaml and DVC's set-up")


def _explain(exc: Exception) -> str:
    parts, seen = [], set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        text = str(exc).strip()
        if text and text not in parts:
            parts.append(text)
        exc = exc.__cause__ or exc.__context__
    return ": ".join(parts)


def reproduce(root: str | Path, stage: str | None = None, force: bool = False) -> list[str]:
    """Reproduce the graph (or ``stage`` and its out-of-date upstream); with ``stage`` and ``force``, exactly
    that stage. Returns the names of the stages that ran, in order. DVC's own logger prints each stage's
    progress ("Running stage 'x':", "Stage 'y' didn't change, skipping")."""
    from dvc.exceptions import DvcException
    from dvc.repo import Repo

    root = Path(root).resolve()
    targets = [stage] if stage else None
    with dvc_env(root), _dvc_streams():
        try:
            with Repo(str(root)) as repo:
                ran = repo.reproduce(targets, force=force, single_item=bool(stage and force))
        except DvcException as exc:
            raise DvcError(_explain(exc)) from exc
    return [getattr(s, "name", None) or str(s.addressing) for s in ran]


def status(root: str | Path) -> dict[str, list]:
    """``Repo.status()``: {stage: [what changed]}; empty when everything is up to date."""
    from dvc.exceptions import DvcException
    from dvc.repo import Repo

    root = Path(root).resolve()
    with dvc_env(root), _dvc_streams():
        try:
            with Repo(str(root)) as repo:
                return repo.status()
        except DvcException as exc:
            raise DvcError(_explain(exc)) from exc


def dvc_dag(root: str | Path) -> str:
    """The output of ``dvc dag`` (ASCII) for the workspace."""
    import subprocess

    root = Path(root).resolve()
    with dvc_env(root):
        proc = subprocess.run([sys.executable, "-m", "dvc", "dag"], cwd=root, capture_output=True, text=True,
                              env=dict(os.environ))
    if proc.returncode != 0:
        raise DvcError(f"dvc dag failed: {proc.stderr.strip() or proc.stdout.strip()}")
    return proc.stdout

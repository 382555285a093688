"""The ``pipeline`` command: run the DVC graph, run one stage, make a workspace, look at artifacts.

Errors the user can fix (a bad param, a broken artifact, a failing stage) are printed in red and exit with
code 2 without a traceback; ``pipeline --debug ...`` (or ``PIPELINE_DEBUG=1``) shows the traceback.
"""

from __future__ import annotations

import functools
import importlib
import importlib.util
import os
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.markup import escape

from pipeline.presets import DEFAULT_PRESET, PRESETS

app = typer.Typer(
    name="pipeline", no_args_is_help=True, add_completion=False, rich_markup_mode=None,
    help="Learn 3-D object pose from unannotated images: a staged DVC pipeline "
         "(prepare → segment → generate → superres → train → merge → evaluate).")

console = Console(soft_wrap=True, highlight=False)
err = Console(stderr=True, soft_wrap=True, highlight=False)

ENV_DEBUG = "PIPELINE_DEBUG"
PRESET_NAMES = "|".join(PRESETS)

WorkspaceOpt = Annotated[Path, typer.Option("--workspace", "-w", metavar="DIR", file_okay=False,
                                            help="workspace root (holds params.yaml, dvc.yaml, artifacts/)")]
SetOpt = Annotated[list[str] | None, typer.Option(
    "--set", metavar="SECTION.KEY=VALUE",
    help="override a param: section.key=value (value parsed as YAML: 3, 0.5, true, [1,2]); repeatable")]


def _debug() -> bool:
    return os.environ.get(ENV_DEBUG, "") not in ("", "0", "false")


def _user_errors() -> tuple[type[BaseException], ...]:
    from meshpose.backends.onnx_session import ModelSignatureError
    from schemas.parquet import ArtifactError
    from stages.base import ConfigError

    return (ConfigError, ArtifactError, ModelSignatureError, RuntimeError, ModuleNotFoundError)


def guarded(fn):
    """Print user-facing errors in red and exit 2 (traceback only with --debug)."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except (typer.Exit, typer.Abort, SystemExit, KeyboardInterrupt):
            raise
        except Exception as exc:
            if _debug() or not isinstance(exc, _user_errors()):
                raise
            kind = type(exc).__name__
            err.print(f"[bold red]error[/bold red] [red]({escape(kind)}): {escape(str(exc))}[/red]")
            raise typer.Exit(2) from None

    return wrapper


@app.callback()
def main(debug: Annotated[bool, typer.Option("--debug", help="show tracebacks of errors")] = False) -> None:
    if debug:
        os.environ[ENV_DEBUG] = "1"  # inherited by the `pipeline stage` commands DVC runs
    _restart_with_malloc_tunables()


def _restart_with_malloc_tunables() -> None:
    """The `pipeline` command restarts itself once so that commands training in this process (`pipeline stage`,
    `pipeline bench`) get pipeline.MALLOC_TUNABLES too; glibc reads them only at a process' start."""
    import sys

    import pipeline

    command = Path(sys.argv[0]).name
    if pipeline.STARTED_WITH_MALLOC_TUNABLES or command != "pipeline" or not sys.platform.startswith("linux"):
        return
    sys.stdout.flush()
    sys.stderr.flush()
    os.execv(sys.executable, [sys.executable, "-m", "pipeline", *sys.argv[1:]])


# --------------------------------------------------------------------------------------------- helpers


def _root(workspace: Path) -> Path:
    return Path(workspace).expanduser().resolve()


def _print_manifest(name: str, root: Path, manifest=None) -> None:
    from pipeline.inspection import manifest_lines, run_seconds
    from schemas.manifest import read_manifest
    from schemas.parquet import ArtifactError

    if manifest is None:
        try:
            manifest = read_manifest(root / "artifacts" / name / "manifest.json")
        except ArtifactError as exc:
            console.print(f"[bold]{escape(name)}[/bold]: [yellow]{escape(str(exc))}[/yellow]")
            return
    for line in manifest_lines(manifest, run_seconds(root / "artifacts" / name)):
        console.print(line)


def _prepare_params(root: Path, preset: str | None, sets: list[str], check_only: bool = False) -> None:
    """Write params.yaml for `run`: rebuild from --preset, edit in place with --set, or keep it as is.
    With ``check_only`` resolve and validate without writing (so a bad --set fails before anything changes)."""
    from pipeline import params as P

    path = root / P.PARAMS_FILE
    old = P.load_params(path) if path.is_file() else None
    old_preset, old_sets = P.read_header(path)
    if preset is not None or old is None:
        preset = preset or DEFAULT_PRESET
        new, header_sets = P.resolve_params(preset, sets), list(sets)
        why = f"from preset '{preset}'" + (f" with {len(sets)} --set" if sets else "")
    elif sets:
        new = P.validate(P.apply_sets(old, sets, known=P.known_structure()))
        preset, header_sets = old_preset, P.merge_sets(old_sets, sets)
        why = f"{len(sets)} --set"
    else:
        P.validate(old)  # fail at start on a bad hand edit; the file stays as it is
        return
    if check_only:
        return
    if P.write_params(path, new, preset, header_sets):
        changes = P.diff_params(old or {}, new) if old is not None else []
        what = f"{len(changes)} change(s)" if old is not None else "created"
        console.print(f"params.yaml {what} ({escape(why)})")
        for change in changes[:20]:
            console.print(f"  {escape(change)}")
        if len(changes) > 20:
            console.print(f"  … and {len(changes) - 20} more")


def _ensure_workspace(root: Path) -> None:
    """A `pipeline init` workspace, or the repository root (DVC initialised there on first use)."""
    from pipeline import dvc_driver
    from pipeline.dvc_graph import write_dvc_yaml
    from pipeline.registry import is_source_tree
    from stages.base import ConfigError

    if not dvc_driver.is_initialised(root):
        if not is_source_tree(root):
            raise ConfigError(f"{root} is not a pipeline workspace (no .dvc); make one with `pipeline init DIR`, "
                              "or run in the repository root")
        dvc_driver.init(root)
        console.print(f"initialised DVC in {escape(str(root))} (no git, analytics off)")
    elif not dvc_driver.is_configured(root):
        dvc_driver.configure(root)
    if write_dvc_yaml(root):
        console.print("dvc.yaml written from the stage registry")


# ------------------------------------------------------------------------------------------------ commands


@app.command(short_help="run the DVC graph (what changed, one stage, or all)")
@guarded
def run(
    preset: Annotated[str | None, typer.Option(
        metavar="PRESET", help=f"rebuild params.yaml from a preset ({PRESET_NAMES}); without it the existing "
                               "params.yaml is used as is (made from 'default' when missing)")] = None,
    stage: Annotated[str | None, typer.Option(
        metavar="NAME", help="only this stage (and its out-of-date upstream)")] = None,
    force: Annotated[bool, typer.Option("--force", help="rerun even if up to date; with --stage, exactly that "
                                                     "stage")] = False,
    set_: SetOpt = None,
    workspace: WorkspaceOpt = Path("."),
) -> None:
    """Run the DVC graph: the stages whose inputs changed (all on the first run), or one stage."""
    from pipeline import dvc_driver
    from pipeline.registry import get_spec

    root = _root(workspace)
    if stage is not None:
        get_spec(stage)
    _prepare_params(root, preset, list(set_ or []), check_only=True)
    _ensure_workspace(root)
    _prepare_params(root, preset, list(set_ or []))
    ran = dvc_driver.reproduce(root, stage=stage, force=force)
    if not ran:
        if stage:
            console.print(f"nothing to do: stage '{escape(stage)}' and its upstream are up to date")
        else:
            console.print("nothing to do: all stages are up to date")
        return
    console.print(f"[green]ran {len(ran)} stage(s): {escape(', '.join(ran))}[/green]")
    for name in ran:
        _print_manifest(name, root)
    if "evaluate" in ran:
        from pipeline.inspection import headline_lines

        console.print("\n[bold]how well the estimator did[/bold] (test images; Acc30 = share within 30°)")
        for line in headline_lines(root):
            console.print(escape(line))


@app.command("stage", short_help="run one stage directly (each DVC stage's cmd)")
@guarded
def stage_cmd(
    name: Annotated[str, typer.Argument(help="stage name (see `pipeline dag`)")],
    shard: Annotated[str | None, typer.Option(
        metavar="I/N", help="run only shard i of n of the objects, e.g. 0/4")] = None,
    workspace: WorkspaceOpt = Path("."),
) -> None:
    """Run one stage directly (what each DVC stage's cmd calls), with the workspace's params.yaml."""
    from pipeline.params import PARAMS_FILE, load_params
    from pipeline.registry import get_spec
    from stages.base import Workspace, parse_shard

    root = _root(workspace)
    spec = get_spec(name)
    parse_shard(shard)
    params = load_params(root / PARAMS_FILE)
    module = spec.module
    manifest = module.run(params, Workspace(root), shard)
    from schemas.manifest import StageManifest

    _print_manifest(name, root, manifest if isinstance(manifest, StageManifest) else None)


@app.command(short_help="make a self-contained workspace (a git repository with DVC)")
@guarded
def init(
    directory: Annotated[Path, typer.Argument(help="workspace folder to create (may exist)", file_okay=False)],
    preset: Annotated[str, typer.Option(
        metavar="PRESET", help=f"preset for params.yaml ({PRESET_NAMES})")] = DEFAULT_PRESET,
    set_: SetOpt = None,
    force: Annotated[bool, typer.Option("--force", help="overwrite an existing params.yaml")] = False,
    git: Annotated[bool, typer.Option("--git/--no-git", help="make the workspace a git repository, so `dvc exp "
                                                             "run` / `dvc exp show` work (--no-git: DVC alone)")]
    = True,
) -> None:
    """Make a self-contained workspace: params.yaml, dvc.yaml, DVC initialised in a git repository (a first
    commit holds the set-up), so DVC's experiments, metrics diffs and remotes work in it."""
    from pipeline import dvc_driver
    from pipeline.dvc_graph import flavour_of, write_dvc_yaml
    from pipeline.params import PARAMS_FILE, resolve_params, write_params

    root = _root(directory)
    params = resolve_params(preset, list(set_ or []))  # validate before touching the disk
    root.mkdir(parents=True, exist_ok=True)
    path = root / PARAMS_FILE
    if path.exists() and not force:
        console.print(f"kept the existing {escape(str(path))} (--force overwrites it)")
    else:
        write_params(path, params, preset, list(set_ or []))
        console.print(f"wrote {escape(str(path))} (preset '{escape(preset)}')")
    flavour = flavour_of(root)
    write_dvc_yaml(root, flavour)
    console.print(f"wrote {escape(str(root / 'dvc.yaml'))} ({flavour} flavour)")
    if dvc_driver.init(root, git=git):
        console.print("initialised DVC (" + ("in a git repository" if git else "no git") + ", analytics off)")
    console.print(f"next: cd {escape(str(root))} && pipeline run"
                  + ("   (or: dvc exp run -S train.epochs=3; dvc exp show)" if git else ""))


@app.command(short_help="print the stage graph")
@guarded
def dag(
    workspace: WorkspaceOpt = Path("."),
    dvc: Annotated[bool, typer.Option("--dvc", help="print `dvc dag` for the workspace instead")] = False,
    write: Annotated[bool, typer.Option("--write", help="(re)write the workspace's dvc.yaml from the registry")]
    = False,
) -> None:
    """The stage graph, in order, each stage with the stages it reads."""
    from pipeline.dvc_graph import dag_lines, flavour_of, write_dvc_yaml

    root = _root(workspace)
    if write:
        changed = write_dvc_yaml(root)
        console.print(f"dvc.yaml {'written' if changed else 'unchanged'} ({flavour_of(root)} flavour)")
    if dvc:
        from pipeline import dvc_driver

        console.print(escape(dvc_driver.dvc_dag(root)), end="")
        return
    for line in dag_lines():
        console.print(escape(line))


def _describe_change(changes: list) -> str:
    parts = []
    for entry in changes:
        if isinstance(entry, str):
            parts.append(entry)
            continue
        for kind, what in entry.items():
            items = []
            for path, state in (what.items() if isinstance(what, dict) else [(what, "")]):
                if isinstance(state, dict):
                    items.append(f"{path} ({', '.join(f'{k} {v}' for k, v in state.items())})")
                else:
                    items.append(f"{path} ({state})" if state else str(path))
            parts.append(f"{kind}: {'; '.join(items)}")
    return " | ".join(parts)


@app.command(short_help="what `pipeline run` would rerun, and why")
@guarded
def status(workspace: WorkspaceOpt = Path(".")) -> None:
    """What `pipeline run` would rerun, and why (DVC status), with each stage's last result."""
    from pipeline import dvc_driver
    from pipeline.dvc_graph import downstream_of
    from pipeline.params import PARAMS_FILE, read_header
    from pipeline.registry import get_registry

    root = _root(workspace)
    if not dvc_driver.is_initialised(root):
        from stages.base import ConfigError

        raise ConfigError(f"{root} is not a pipeline workspace (no .dvc); make one with `pipeline init DIR`")
    preset, sets = read_header(root / PARAMS_FILE)
    console.print(f"workspace {escape(str(root))}; params: preset {escape(preset or '?')}"
                  + (f", --set {escape(' '.join(sets))}" if sets else ""))
    changed = dvc_driver.status(root)
    names = [str(k).split(":")[-1] for k in changed]
    after = downstream_of(names)
    for name in get_registry():
        if name in names:
            key = next(k for k in changed if str(k).split(":")[-1] == name)
            console.print(f"[yellow]{escape(name)}: out of date[/yellow] - {escape(_describe_change(changed[key]))}")
        elif name in after:
            console.print(f"[yellow]{escape(name)}: will rerun after its upstream[/yellow]")
        else:
            console.print(f"[green]{escape(name)}: up to date[/green]")
    if not changed:
        console.print("nothing to do: all stages are up to date")


@app.command("inspect", short_help="summarise an artifact; `inspect views OBJECT_ID`: contact sheet; "
                                   "`inspect pose IMAGE_ID`: ground-truth overlay")
@guarded
def inspect_cmd(
    artifact: Annotated[str, typer.Argument(help="a Parquet/NPZ/manifest.json/CSV file or a stage folder; or "
                                                 "`views` followed by an OBJECT_ID for a contact sheet")],
    object_id: Annotated[str | None, typer.Argument(help="with `views`: the object whose view set to show")]
    = None,
    stage: Annotated[str, typer.Option(help="with `views`: generate or superres")] = "generate",
    out: Annotated[Path | None, typer.Option(help="with `views`: PNG to write "
                                             "(default artifacts/inspect/<object>_views.png)")] = None,
    thumb: Annotated[int, typer.Option(help="with `views`: thumbnail size in pixels", min=16)] = 128,
    rows: Annotated[int, typer.Option(help="rows of a table to show", min=0)] = 5,
    workspace: WorkspaceOpt = Path("."),
) -> None:
    """Summarise an artifact (schema, row count, first rows, numeric summary; NPZ keys/shapes/dtypes/range;
    manifest counts and rejections), or `inspect views OBJECT_ID`: a contact sheet PNG labelled Δaz/Δel."""
    from pipeline import inspection

    root = _root(workspace)
    if artifact == "views" and object_id is not None:
        if stage not in ("generate", "superres"):
            from stages.base import ConfigError

            raise ConfigError(f"--stage {stage!r}: view sets come from 'generate' or 'superres'")
        path = inspection.views_contact_sheet(root, object_id, stage, out, thumb)
        console.print(escape(str(path)))
        return
    if artifact == "pose" and object_id is not None:
        console.print(escape(str(inspection.pose_overlay(root, object_id, out))))
        return
    if object_id is not None:
        from stages.base import ConfigError

        raise ConfigError(f"unexpected argument {object_id!r} (only `inspect views OBJECT_ID` and "
                          "`inspect pose IMAGE_ID` take two)")
    inspection.inspect_path(inspection.resolve_artifact(artifact, root), console, rows)


@app.command(short_help="print or write the resolved params.yaml")
@guarded
def params(
    preset: Annotated[str | None, typer.Option(
        metavar="PRESET", help=f"resolve from a preset ({PRESET_NAMES}) instead of the workspace's "
                               "params.yaml")] = None,
    set_: SetOpt = None,
    write: Annotated[bool, typer.Option("--write", help="write the result to the workspace's params.yaml")]
    = False,
    workspace: WorkspaceOpt = Path("."),
) -> None:
    """Print the resolved params (Config defaults ← preset ← --set), or write them to params.yaml."""
    from pipeline import params as P

    root = _root(workspace)
    path = root / P.PARAMS_FILE
    sets = list(set_ or [])
    if preset is None and path.is_file():
        old_preset, old_sets = P.read_header(path)
        resolved = P.validate(P.apply_sets(P.load_params(path), sets, known=P.known_structure()))
        preset, header_sets = old_preset, P.merge_sets(old_sets, sets)
    else:
        preset = preset or DEFAULT_PRESET
        resolved, header_sets = P.resolve_params(preset, sets), sets
    if write:
        changed = P.write_params(path, resolved, preset, header_sets)
        console.print(f"{escape(str(path))} {'written' if changed else 'unchanged'}")
    else:
        console.print(escape(P.dump_params(resolved, preset, header_sets)), end="")


# ------------------------------------------------------------------- commands implemented in other modules

_LAZY = {
    "predict": "estimate the pose of new images with a trained workspace",
    "align": "the alignment of the learned frame to your object frame, from one annotated photo",
    "bench": "benchmarks: accuracy and speed, written as JSON + markdown + plots",
    "export": "export models: a trained estimator to ONNX + NPZ, Zero-1-to-3 to ONNX",
}


def _register_lazy(name: str, help_text: str) -> None:
    """``pipeline <name> ...`` forwards to ``pipeline/<name>.py``'s typer ``app`` (imported only when used).
    Registered only when that module exists."""
    try:
        if importlib.util.find_spec(f"pipeline.{name}") is None:
            return
    except (ImportError, ValueError):
        return

    @app.command(name, help=help_text, add_help_option=False,
                 context_settings={"allow_extra_args": True, "ignore_unknown_options": True})
    @guarded
    def _forward(ctx: typer.Context) -> None:
        module = importlib.import_module(f"pipeline.{name}")
        sub = getattr(module, "app", None)
        if sub is None:
            raise RuntimeError(f"pipeline/{name}.py has no typer `app`")
        sub(args=list(ctx.args), prog_name=f"pipeline {name}")


for _name, _help in _LAZY.items():
    _register_lazy(_name, _help)


if __name__ == "__main__":  # pragma: no cover
    app()

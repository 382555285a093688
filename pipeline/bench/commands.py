"""The ``pipeline bench`` commands (typer): accuracy, ablation, speed — thin shells over the suite modules."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.markup import escape

from pipeline.bench.ablation import ABLATION_TABLES, run_ablation
from pipeline.bench.accuracy import BACKGROUNDS, CATEGORIES, DataSetting, parse_shape_folder, run_accuracy
from pipeline.bench.budgets import BUDGETS, get_budget, with_sets
from pipeline.bench.report import console
from pipeline.bench.speed import run_speed
from stages.base import ConfigError

__all__ = ["app"]

app = typer.Typer(name="pipeline bench", no_args_is_help=True, add_completion=False, rich_markup_mode=None,
                  pretty_exceptions_enable=False,
                  help="Benchmarks: accuracy (Table 1), ablation (Tables 3, 4, emulator noise) and speed, written "
                       "as JSON + markdown + PNG under artifacts/bench/.")


def _split_list(text: str, allowed: Iterable[str] | None, what: str) -> list[str]:
    items = [t.strip() for t in text.split(",") if t.strip()]
    if items == ["none"]:
        return []
    if allowed is not None:
        bad = [t for t in items if t not in allowed]
        if bad:
            raise ConfigError(f"{what} {bad}: choose from {', '.join(allowed)}")
    return items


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
    errors = [r for r in result.get("rows", result.get("runs", [])) if "error" in r]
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


@app.command(short_help="the method against its upper bound, one lever per row, validation and test, seeds")
def levers(
    budget: BudgetOpt = "run",
    worlds: Annotated[str, typer.Option(metavar="LIST", help="hard, clean, cad (comma-separated)")] = "hard,clean",
    splits: Annotated[str, typer.Option(metavar="LIST", help="validation, test (comma-separated)")]
    = "validation,test",
    seeds: Annotated[str | None, typer.Option(metavar="LIST", help="base.seed values, comma-separated (default: "
                                                                   "the budget's; 'run': 0,1,2)")] = None,
    rows: Annotated[str | None, typer.Option(metavar="LIST", help="row names to run (default: all), "
                                                                  "comma-separated")] = None,
    cad: Annotated[Path | None, typer.Option(metavar="DIR", file_okay=False,
                                             help="with --worlds cad: a folder of one category's CAD meshes "
                                                  "(its last mesh tests, the others train)")] = None,
    sets: SetOpt = None,
    out: OutOpt = None,
    fresh: FreshOpt = False,
    workspace: WorkspaceOpt = Path("."),
) -> None:
    """One row per lever (the paper's method first, then one lever added per row), each on the validation and the
    test split over several seeds, zero-annotation beside its upper bound, in each world asked for."""
    from pipeline.bench.levers import ROWS, WORLDS, run_levers, world_sets

    b = with_sets(get_budget(budget), sets)
    chosen_worlds = _split_list(worlds, WORLDS, "--worlds")
    chosen_splits = _split_list(splits, ("validation", "test"), "--splits")
    try:
        seed_list = [int(x) for x in _split_list(seeds, None, "--seeds")] if seeds else list(b.seeds)
    except ValueError:
        raise ConfigError(f"--seeds {seeds!r}: expected integers, e.g. 0,1,2") from None
    names = [r.name for r in ROWS]
    picked = _split_list(rows, names, "--rows") if rows else names
    for world in chosen_worlds:
        world_sets(world, str(cad) if cad else None)  # a bad --cad fails before any run
    o = _out(out, workspace)
    command = _command("levers", [("--budget", budget), ("--worlds", worlds), ("--splits", splits),
                                  ("--seeds", seeds), ("--rows", rows), ("--cad", cad), ("--set", sets or [])])
    result = run_levers(b, o, tuple(r for r in ROWS if r.name in picked), chosen_worlds, chosen_splits, seed_list,
                        str(cad) if cad else None, fresh=fresh, say=_say, command=command)
    _finish(result, o, "levers")

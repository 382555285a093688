"""``pipeline bench levers``: the method against its upper bound, one lever per row, on the validation and the test
split, over several seeds (mean ± std) — and the same rows in other worlds (the clean world, CAD shapes).

A row is a full list of ``--set`` overrides over the budget's preset: the paper's method first, then each row
adds one lever to the row before it (:data:`ROWS`). Settings are chosen on the validation split (other shapes,
other poses) and reported on the test split; train and merge read only the training images, so the two splits of
a (row, seed) share the trained model (``pipeline.bench.chain``) and cost one more evaluate each.

Worlds (``--worlds``): ``hard`` — the default world (meshpose.synth.world); ``clean`` — the first, easy world (the
``clean`` preset's overrides); ``cad`` — trained on some of a category's CAD meshes and tested on the others
(``--cad DIR``: the first meshes of the folder train, the last one tests; the validation split stays
procedural).
"""

from __future__ import annotations

import datetime as _dt
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.bench.budgets import Budget
from pipeline.bench.chain import ChainRunner
from pipeline.bench.report import chain_metrics, fmt, header, machine, pyplot, write_result

__all__ = ["Row", "ROWS", "WORLDS", "world_sets", "run_levers", "levers_markdown", "levers_png", "aggregate"]


@dataclass(frozen=True)
class Row:
    """One row: its overrides, and whether it trains on the budget's photos (``num_train``, ``num_views`` views each)
    or, as the default did before 24 × 42, on half of them with twice the views each (at most the paper's 84): the
    same number of training views either way."""

    name: str
    description: str
    sets: tuple[str, ...]
    half_the_photos: bool = True

    def size_sets(self, budget: Budget) -> list[str]:
        """``prepare.num_train`` and ``generate.num_views`` of this row at ``budget``."""
        if not self.half_the_photos:
            return [f"prepare.num_train={budget.num_train}", f"generate.num_views={budget.num_views}"]
        return [f"prepare.num_train={max(1, budget.num_train // 2)}",
                f"generate.num_views={min(84, 2 * budget.num_views)}"]


# each row switches one lever on over the row before; the last row is the default preset
_NO_FEATURE_MASKS = ("evaluate.feature_masks=false",)
_NO_BACKGROUNDS = ("train.background_aug=0", *_NO_FEATURE_MASKS)
_NO_DARKENING = ("train.paint_darken=0", *_NO_BACKGROUNDS)
_NO_PRIOR = ("evaluate.elevation_prior_weight=0", *_NO_DARKENING)
_UNREFINED = ("evaluate.silhouette_refine_iterations=0", *_NO_PRIOR)
_TILTED_FRAME = ("merge.level_frame=false", *_UNREFINED)
_FULL_ALIGNMENT = ("evaluate.alignment=rotation", *_TILTED_FRAME)
_SHADOW_KEPT = ("segment.remove_shadow=false", *_FULL_ALIGNMENT)
_NO_SILHOUETTE = ("evaluate.silhouette_weight=0", *_SHADOW_KEPT)
_NO_HULLS = ("merge.hull_alignment=none", "merge.finetune_epochs=2", *_NO_SILHOUETTE)
_FAITHFUL_MERGE = ("merge.strategy=faithful", *_NO_HULLS)
PAPER = ("train.orbit_calibration=false", *_FAITHFUL_MERGE)
ROWS: tuple[Row, ...] = (
    Row("paper", "the paper: P_y = I (nominal LookAt poses), faithful single-anchor merge, 2 fine-tune epochs, "
                 "the features' score alone, the one image's whole rotation aligns", PAPER),
    Row("+ orbit calibration", "each view set's input camera estimated from its silhouettes; true orbit",
        _FAITHFUL_MERGE),
    Row("+ robust merge", "flip-aware consensus merge against the growing category mesh", _NO_HULLS),
    Row("+ hull alignment", "the merge's front/back and alignments refined by the instances' carved hulls, 10 "
                            "fine-tune epochs", _NO_SILHOUETTE),
    Row("+ silhouette term", "the top-k hypotheses rescored by the hulls' silhouette against the mask",
        _SHADOW_KEPT),
    Row("+ shadow-free masks", "segment's masks without the photos' ground shadow", _FULL_ALIGNMENT),
    Row("+ alignment about up", "the one annotated image fixes only the learned frame's turn about up",
        _TILTED_FRAME),
    Row("+ levelled frame", "the category model turned so that the instances' mean up is its up", _UNREFINED),
    Row("+ silhouette refinement", "each rescored hypothesis moved by a pattern search on the features' score + "
                                   "the silhouette term", _NO_PRIOR),
    Row("+ elevation prior", "each hypothesis penalised by how far its camera lies outside the band of the training "
                             "photos' elevations", _NO_DARKENING),
    Row("+ paint darkening", "a quarter of the training views' paint darkened, so light cars stand in for dark "
                             "ones", _NO_BACKGROUNDS),
    Row("+ more photos, fewer views", "twice the photos with half the generated views each (the budget's sizes; "
                                      "the default's 24 × 42 instead of 12 × 84)", _NO_BACKGROUNDS,
        half_the_photos=False),
    Row("+ background augmentation", "a quarter of the training views composited over a procedural texture, so "
                                      "cluttered photos are not out of distribution", _NO_FEATURE_MASKS,
        half_the_photos=False),
    Row("+ feature masks", "a photo segment rejects (clutter) masked by the model's own foreground head, so the "
                           "silhouette term runs on it; the white photos segment masks are untouched", (),
        half_the_photos=False),
)
WORLDS = ("hard", "clean", "cad")


def world_sets(world: str, cad: str | None = None) -> list[str]:
    """The overrides that make a world (module docstring). Each world sets every key the clean world changes, so
    it is the same world whatever the budget's preset (the smoke preset is the clean world)."""
    from pipeline.presets import CLEAN_WORLD

    if world == "hard":
        from pipeline.params import defaults

        hard = defaults()
        return [f"{section}.{key}={_yaml(hard[section][key])}" for section, values in CLEAN_WORLD.items()
                for key in values]
    if world == "clean":
        return [f"{section}.{key}={_yaml(value)}" for section, values in CLEAN_WORLD.items()
                for key, value in values.items()]
    if world == "cad":
        from meshpose.synth import MESH_SUFFIXES
        from stages.base import ConfigError

        if cad is None:
            raise ConfigError("--worlds cad needs --cad DIR (a folder of one category's CAD meshes)")
        files = sorted(p for p in Path(cad).expanduser().resolve().iterdir() if p.suffix.lower() in MESH_SUFFIXES)
        if len(files) < 2:
            raise ConfigError(f"--cad {cad}: needs at least 2 mesh files (some train, the last tests)")
        train = ",".join(str(f) for f in files[:-1])
        return world_sets("hard") + [f"prepare.train_shapes={_yaml(train)}",
                                     f"prepare.test_shapes={_yaml(str(files[-1]))}"]
    raise ValueError(f"unknown world {world!r}")


def _yaml(value) -> str:
    import json

    return json.dumps(value) if isinstance(value, str | list | tuple) else str(value).lower() \
        if isinstance(value, bool) else str(value)


def _numbers(metrics: dict[str, dict]) -> dict[str, float]:
    za, ub = metrics.get("zero_annotation", {}), metrics.get("upper_bound", {})
    out = {"za_acc30_aligners": (za.get("acc30_over_aligners") or [np.nan])[0], "za_acc30_seed": za.get("acc30"),
           "za_acc10": za.get("acc10"), "za_median": za.get("median_deg")}
    if ub:
        out |= {"ub_acc30": ub.get("acc30"), "ub_acc30_aligners": (ub.get("acc30_over_aligners") or [np.nan])[0],
                "ub_acc10": ub.get("acc10"), "ub_median": ub.get("median_deg")}
    return {k: (np.nan if v is None else float(v)) for k, v in out.items()}


def aggregate(rows: list[dict[str, Any]], keys: tuple[str, ...]) -> list[dict[str, Any]]:
    """Group ``rows`` by ``keys``; every numeric field becomes {mean, std, n} over the group (the seeds)."""
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        if "error" not in r:
            groups.setdefault(tuple(r[k] for k in keys), []).append(r)
    out = []
    for key, members in groups.items():
        agg = dict(zip(keys, key, strict=True)) | {"seeds": sorted(m["seed"] for m in members)}
        for name in members[0]["numbers"]:
            values = np.array([m["numbers"][name] for m in members], float)
            values = values[np.isfinite(values)]
            agg[name] = {"mean": float(values.mean()) if len(values) else None,
                         "std": float(values.std(ddof=1)) if len(values) > 1 else 0.0, "n": int(len(values))}
        out.append(agg)
    return out


def run_levers(budget: Budget, out: Path, rows: tuple[Row, ...], worlds: list[str], splits: list[str],
               seeds: list[int], cad: str | None = None, fresh: bool = False, say: Callable[[str], None] = print,
               command: str = "") -> dict[str, Any]:
    started = time.time()
    runner = ChainRunner(out / "levers", say, fresh=fresh)
    results: list[dict[str, Any]] = []
    for world in worlds:
        for row in rows:
            for split in (["test"] if world == "cad" else splits):
                for seed in seeds:
                    name = f"{world}-{_slug(row.name)}-{split}-s{seed}"
                    say(f"[{world} | {row.name} | {split} | seed {seed}]")
                    sets = list(budget.sets) + world_sets(world, cad) + list(row.sets) + row.size_sets(budget) + [
                        f"base.seed={seed}", f"prepare.eval_split={split}",
                        f"prepare.num_test={budget.num_test}", f"prepare.num_validation={budget.validation_images}"]
                    entry = {"world": world, "row": row.name, "split": split, "seed": seed, "workspace": name}
                    try:
                        run = runner.run(name, budget.preset, sets)
                    except Exception as exc:  # one broken cell must not lose the others
                        say(f"  error: {type(exc).__name__}: {exc}")
                        results.append(entry | {"error": f"{type(exc).__name__}: {exc}"})
                        continue
                    numbers = _numbers(chain_metrics(run.root))
                    say(f"  zero-annotation acc30 {numbers['za_acc30_aligners']:.3f} (mean over aligners), "
                        f"{numbers['za_acc30_seed']:.3f} (seed's); upper bound {numbers.get('ub_acc30', np.nan):.3f}")
                    results.append(entry | {"numbers": numbers, "seconds": round(sum(run.seconds.values()), 1)})
    result = {"suite": "levers", "command": command, "date": _dt.date.today().isoformat(),
              "seconds": round(time.time() - started, 1), "budget": asdict(budget), "machine": machine(),
              "rows": [asdict(r) for r in rows], "worlds": worlds, "splits": splits, "seeds": seeds, "cad": cad,
              "runs": results, "cells": aggregate(results, ("world", "row", "split"))}
    write_result(out, "levers", result, levers_markdown(result), lambda p: levers_png(result, p))
    return result


def _slug(name: str) -> str:
    return "".join(ch if ch.isalnum() else "_" for ch in name).strip("_").lower() or "row"


def _pm(cell: dict | None, digits: int = 3) -> str:
    if not cell or cell.get("mean") is None:
        return "–"
    return f"{fmt(cell['mean'], digits)} ± {fmt(cell['std'], digits)}"


def levers_markdown(result: dict[str, Any]) -> str:
    lines = header("pipeline bench levers: one lever per row, validation and test splits, mean ± std over seeds",
                   result)
    lines += [f"Seeds {result['seeds']}; each cell is the mean ± std over them. Zero-annotation: one annotated test "
              "image aligns the learned frame; 'mean over aligners' averages Acc30 over every choice of that image "
              "(the headline), 'seed's' is the paper's single seed-drawn one. The upper bound (exact views, true "
              "poses) is scored as it is and under the same alignments.", ""]
    descriptions = {r["name"]: r["description"] for r in result["rows"]}
    lines += ["| world | row | split | ZA Acc30 mean over aligners | ZA Acc30 seed's aligner | ZA Acc10 | ZA median ° "
              "| UB Acc30 as is | UB Acc30 mean over aligners | UB median ° |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    for c in result["cells"]:
        lines.append(f"| {c['world']} | {c['row']} | {c['split']} | {_pm(c.get('za_acc30_aligners'))} | "
                     f"{_pm(c.get('za_acc30_seed'))} | {_pm(c.get('za_acc10'))} | {_pm(c.get('za_median'), 1)} | "
                     f"{_pm(c.get('ub_acc30'))} | {_pm(c.get('ub_acc30_aligners'))} | {_pm(c.get('ub_median'), 1)} |")
    lines += ["", "Rows:", ""] + [f"- **{name}**: {text}" for name, text in descriptions.items()]
    errors = [r for r in result["runs"] if "error" in r]
    if errors:
        lines += ["", "Failed runs:", ""] + [f"- {r['workspace']}: {r['error']}" for r in errors]
    return "\n".join(lines) + "\n"


def levers_png(result: dict[str, Any], path: Path) -> None:
    plt = pyplot()
    cells = result["cells"]
    labels = [f"{c['world']}\n{c['row']}\n{c['split']}" for c in cells]
    x = np.arange(len(cells))
    fig, ax = plt.subplots(figsize=(max(6.0, 0.9 * len(cells) + 2), 3.8), dpi=100)
    for offset, key, label in ((-0.2, "za_acc30_aligners", "zero-annotation (mean over aligners)"),
                               (0.0, "za_acc30_seed", "zero-annotation (seed's aligner)"),
                               (0.2, "ub_acc30_aligners", "upper bound (mean over aligners)")):
        means = [(c.get(key) or {}).get("mean") or 0.0 for c in cells]
        stds = [(c.get(key) or {}).get("std") or 0.0 for c in cells]
        ax.bar(x + offset, means, 0.2, yerr=stds, capsize=3, label=label)
    ax.set_xticks(x, labels, fontsize=7)
    ax.set_ylabel("Acc30")
    ax.set_ylim(0, 1.05)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)

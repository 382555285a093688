"""``pipeline bench accuracy``: the paper's Table 1 on our data, per category and background — zero-annotation
(1 annotated test image aligns the frame), few-shot k (stage few_shot), the supervised classifier with the same k
annotations (stage supervised) and the upper bound (true poses, exact views). Cells: median error °, Acc10, Acc30.
"""

from __future__ import annotations

import datetime as _dt
import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from pipeline.bench.budgets import Budget
from pipeline.bench.chain import ChainRunner
from pipeline.bench.report import (
    cell,
    chain_metrics,
    fmt,
    header,
    machine,
    pyplot,
    row,
    write_result,
)
from stages.base import ConfigError

__all__ = ["CATEGORIES", "BACKGROUNDS", "DataSetting", "parse_shape_folder", "run_accuracy", "accuracy_markdown",
           "accuracy_png"]

CATEGORIES = ("car", "bus", "aeroplane")
BACKGROUNDS = ("white", "clutter")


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


METHOD_LABELS = {"ours": "ours (zero-annotation at 1, few-shot at k)", "supervised": "supervised classifier",
                 "upper_bound": "upper bound (true poses, exact views)"}


def run_accuracy(budget: Budget, out: Path, settings: list[DataSetting], ks: list[int], with_supervised: bool = True,
                 fresh: bool = False, say: Callable[[str], None] = print, command: str = "") -> dict[str, Any]:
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
            chain = chain_metrics(zero.root)
        except Exception as exc:  # one broken setting must not lose the others
            say(f"  error: {type(exc).__name__}: {exc}")
            rows.append(desc | {"method": "ours", "k": 1, "error": f"{type(exc).__name__}: {exc}"})
            continue
        chain_s = round(sum(zero.seconds.values()), 1)
        rows.append(row(desc, chain.get("zero_annotation"), method="ours", k=1, instances=budget.num_train,
                         workspace=zero.root.name, seconds=chain_s))
        if "upper_bound" in chain:
            rows.append(row(desc, chain["upper_bound"], method="upper_bound", k=None, instances=budget.num_train,
                             workspace=zero.root.name))
        for k in ks:
            num_train = max(budget.num_train, k)
            fs_epochs, sup_epochs = _protocol_epochs(budget, zero.params["train"]["epochs"], num_train, k)
            kinds = [("few_shot", fs_epochs, "ours")] + ([("supervised", sup_epochs, "supervised")]
                                                          if with_supervised else [])
            for stage, epochs, method in kinds:
                sets = common + [f"prepare.num_train={num_train}", f"{stage}.k={k}"]
                sets += [f"{stage}.epochs={epochs}"] if epochs else []
                try:
                    run = runner.run(f"{setting.label}-n{num_train}-{stage}{k}", budget.preset, sets,
                                     stages=(stage,))
                    m = json.loads((run.root / "artifacts" / stage / "metrics.json").read_text())
                except Exception as exc:
                    say(f"  error: {stage} {k}: {type(exc).__name__}: {exc}")
                    rows.append(desc | {"method": method, "k": k, "error": f"{type(exc).__name__}: {exc}"})
                    continue
                metrics, seconds = m["metrics"], run.seconds.get(stage, 0.0)
                say(f"  {metrics['protocol']}: acc30 {metrics['acc30']:.3f} acc10 {metrics['acc10']:.3f} median "
                    f"{metrics['median_deg']:.1f} ({seconds} s{', reused' if stage in run.reused else ''})")
                rows.append(row(desc, metrics, method=method, k=k, instances=num_train, workspace=run.root.name,
                                seconds=seconds, info=m.get("info")))
    result = {"suite": "accuracy", "command": command, "date": _dt.date.today().isoformat(),
              "seconds": round(time.time() - started, 1), "budget": asdict(budget), "machine": machine(),
              "few_shot_k": ks, "rows": rows,
              "notes": _accuracy_notes(budget)}
    write_result(out, "accuracy", result, accuracy_markdown(result), lambda p: accuracy_png(result, p))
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
        "annotated anchor mesh (stages/few_shot.py).",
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
    lines = header("pipeline bench accuracy: the paper's Table 1 on our data", result)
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
                cells.append(cell(match))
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
        over_text = " / ".join(fmt(v, 3) for v in over) if over else "–"
        lines.append(f"| {r['setting']} | {r.get('protocol', r['method'])} | {r.get('k') or '–'} | "
                     f"{r.get('instances', '–')} | {r.get('count', '–')} | {fmt(r.get('median_deg'), 1)} | "
                     f"{fmt(r.get('acc10'), 3)} | {fmt(r.get('acc30'), 3)} | {fmt(r.get('acc30_top3'), 3)} | "
                     f"{over_text} | {fmt(r.get('acc30_oracle_alignment'), 3)} | "
                     f"{r.get('seconds', '–')} | {r.get('workspace', '')} |")
    return "\n".join(lines) + "\n"


def accuracy_png(result: dict[str, Any], path: Path) -> None:
    import numpy as np

    plt = pyplot()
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

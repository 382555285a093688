"""``pipeline bench ablation``: the paper's Table 3 (views per object), Table 4 (unannotated instances) and the
emulator's noise (σ_az, Janus p), zero-annotation on one category, each with its upper bound where it differs."""

from __future__ import annotations

import datetime as _dt
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any

from pipeline.bench.accuracy import DataSetting
from pipeline.bench.budgets import Budget
from pipeline.bench.chain import ChainRunner
from pipeline.bench.report import chain_metrics, fmt, header, machine, mean_over_aligners, pyplot, row, write_result

__all__ = ["ABLATION_TABLES", "ablation_variants", "run_ablation", "ablation_markdown", "ablation_png"]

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
            chain = chain_metrics(run.root)
        except Exception as exc:
            say(f"  error: {type(exc).__name__}: {exc}")
            rows.append(base | {"method": "ours", "error": f"{type(exc).__name__}: {exc}"})
            continue
        seconds = round(sum(run.seconds.values()), 1)
        za = chain.get("zero_annotation")
        if za:
            say(f"  zero-annotation: acc30 {za['acc30']:.3f} acc10 {za['acc10']:.3f} median {za['median_deg']:.1f}")
        rows.append(row(base, za, method="ours", workspace=run.root.name, seconds=seconds))
        if "upper_bound" in chain:
            rows.append(row(base, chain["upper_bound"], method="upper_bound", workspace=run.root.name))
    result = {"suite": "ablation", "command": command, "date": _dt.date.today().isoformat(),
              "seconds": round(time.time() - started, 1), "budget": asdict(budget), "machine": machine(),
              "category": category, "background": background, "tables": tables, "rows": rows,
              "notes": [f"Zero-annotation on {category} ({background} background), {budget.num_test} test images. "
                        f"Unless varied: {budget.num_train} instances, {budget.num_views} views per instance, "
                        "σ_az 10°, σ_el 5°, Janus p 0.05.",
                        "The upper bound (exact views, true poses) is measured in the same run; it does not depend "
                        "on the emulator's noise, so the noise table measures it once (default noise).",
                        "1 view per object: merge's fine-tune is off (it cannot train on a single merged view)."]}
    write_result(out, "ablation", result, ablation_markdown(result), lambda p: ablation_png(result, p))
    return result


_TABLE_TITLES = {("views", "views per object"): "Table 3: views per object",
                 ("instances", "unannotated instances"): "Table 4: unannotated instances",
                 ("noise", "sigma_azimuth_deg"): "Emulator noise: σ_az (°)",
                 ("noise", "janus_p"): "Emulator noise: Janus p"}


def ablation_markdown(result: dict[str, Any]) -> str:
    lines = header("pipeline bench ablation: the paper's Tables 3 and 4, and emulator noise", result)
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
            lines.append(f"| {value} | {fmt((za or {}).get('median_deg'), 1)} | {fmt((za or {}).get('acc10'), 3)} "
                         f"| {fmt((za or {}).get('acc30'), 3)} | {fmt(mean_over_aligners(za), 3)} "
                         f"| {fmt((ub or {}).get('median_deg'), 1)} | "
                         f"{fmt((ub or {}).get('acc10'), 3)} | {fmt((ub or {}).get('acc30'), 3)} | "
                         f"{(za or {}).get('seconds', '–')} |")
        lines.append("")
    return "\n".join(lines) + "\n"


def ablation_png(result: dict[str, Any], path: Path) -> None:
    plt = pyplot()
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
            means = [mean_over_aligners(p[1]) for p in pts]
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

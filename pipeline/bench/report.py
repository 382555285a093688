"""What every bench suite writes: the machine it ran on, the table cells, JSON + markdown + PNG files."""

from __future__ import annotations

import contextlib
import json
import os
import platform
from collections.abc import Callable
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.markup import escape

__all__ = ["console", "machine", "fmt", "mean_over_aligners", "cell", "header", "write_result", "json_default",
           "pyplot", "spread", "chain_metrics", "row"]

console = Console(soft_wrap=True, highlight=False)


def machine() -> dict[str, Any]:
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


def fmt(value, digits: int = 2, pct: bool = False) -> str:
    if value is None:
        return "–"
    if isinstance(value, float) and value != value:  # NaN
        return "–"
    return f"{value:.{digits}f}"


def mean_over_aligners(row: dict | None) -> float | None:
    """Acc30 averaged over every choice of the zero-annotation aligner image (None for other protocols)."""
    over = (row or {}).get("acc30_over_aligners")
    return over[0] if over else None


def cell(row: dict | None) -> str:
    if row is None:
        return "–"
    if "error" in row:
        return "error"
    text = f"{fmt(row.get('median_deg'), 1)} / {fmt(row.get('acc10'))} / {fmt(row.get('acc30'))}"
    mean = mean_over_aligners(row)
    return text if mean is None else f"{text} ({fmt(mean)})"


def header(title: str, result: dict[str, Any]) -> list[str]:
    m = result["machine"]
    load = f", load average {m['load_average']}" if "load_average" in m else ""
    return [f"# {title}", "",
            f"Command: `{result['command']}`  ",
            f"Date: {result['date']}; wall time {result['seconds'] / 60:.1f} min; budget `{result['budget']['name']}` "
            f"({result['budget']['description']})  ",
            f"Machine: {m.get('cpu_model', m['processor'])}, {m['cpus']} CPUs, torch {m['torch']} "
            f"({m['torch_threads']} threads, OMP_WAIT_POLICY={m['omp_wait_policy'] or 'unset'}{load})"
            + (f", GPU {m['cuda_device']}" if "cuda_device" in m else ""), ""]


def write_result(out: Path, suite: str, result: dict[str, Any], markdown: str, plot: Callable[[Path], None]) -> None:
    from schemas.io import atomic_write_text

    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / f"{suite}.json", json.dumps(result, indent=2, default=json_default))
    atomic_write_text(out / f"{suite}.md", markdown)
    try:
        plot(out / f"{suite}.png")
    except Exception as exc:  # a plot must never lose the numbers
        console.print(f"[yellow]warning: {escape(suite)}.png not written ({escape(str(exc))})[/yellow]")


def json_default(value):
    import numpy as np

    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    return str(value)


def pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def spread(values: list[float]) -> dict[str, float]:
    import numpy as np

    v = np.asarray(values, float)
    if v.size == 0:
        return {"n": 0}
    q = np.percentile(v, [25, 75])
    return {"median": float(np.median(v)), "p25": float(q[0]), "p75": float(q[1]), "min": float(v.min()),
            "max": float(v.max()), "n": int(v.size)}


def chain_metrics(root: Path) -> dict[str, dict]:
    """{protocol: its metrics} of a workspace's evaluate run (artifacts/metrics.json), each with evaluate's
    seconds per image (artifacts/evaluate/run_info.json)."""
    root = Path(root)
    data = json.loads((root / "artifacts" / "metrics.json").read_text())
    try:
        seconds = json.loads((root / "artifacts" / "evaluate" / "run_info.json").read_text()).get("seconds_per_image")
    except (OSError, ValueError):
        seconds = None
    return {name: value | {"seconds_per_image": seconds} for name, value in data.items()
            if isinstance(value, dict) and "protocol" in value}


def row(base: dict[str, Any], metrics: dict[str, Any] | None, **extra) -> dict[str, Any]:
    """A result row: ``base`` (the setting), the metrics' numbers, ``extra``."""
    out = dict(base) | extra
    if metrics is not None:
        for key in ("protocol", "count", "median_deg", "acc10", "acc30", "acc30_top3"):
            if key in metrics:
                out[key] = metrics[key]
        for key in ("acc30_over_aligners", "acc30_oracle_alignment"):
            if metrics.get(key) is not None:
                out[key] = metrics[key]
    return out

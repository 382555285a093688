"""``pipeline bench speed``: per-image pose inference, fast mode vs the NeMo-style reference on the same model and
test images (both through ``meshpose.inference.predictor.PoseEstimator``); training images/s (the train stage's own
per-epoch rates); rasteriser images/s and the Zero-1-to-3 sampler's overhead per step (``benchmarks``); medians
with their spread."""

from __future__ import annotations

import datetime as _dt
import json
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any

from pipeline.bench.budgets import Budget
from pipeline.bench.chain import ChainRunner
from pipeline.bench.report import header, machine, pyplot, spread, write_result

__all__ = ["run_speed", "speed_markdown", "speed_png"]


def run_speed(budget: Budget, out: Path, workspace: Path | None = None, fresh: bool = False,
              say: Callable[[str], None] = print, command: str = "") -> dict[str, Any]:
    import numpy as np
    import torch

    from benchmarks import bench_rasterizer, bench_sampler
    from meshpose.geometry.pose import geodesic_distance
    from meshpose.inference.predictor import PoseEstimator, SearchSettings
    from meshpose.metrics import oracle_alignment, rotation_errors_deg
    from pipeline.params import PARAMS_FILE, load_params, validate
    from stages.base import Workspace
    from stages.catalog.models import model_folder
    from stages.catalog.test_split import test_set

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
    search = SearchSettings.from_section(params["evaluate"])
    tests = test_set(ws, params["base"]["category"], budget.speed_images)
    results: dict[str, Any] = {}

    # --- pose inference, fast vs reference, same model and images
    say("pose inference: fast mode vs the NeMo-style reference")
    t0 = time.perf_counter()
    fast = PoseEstimator.load(model_folder(ws, "merge"), search.model_copy(update={"mode": "fast"}))
    grid_s = time.perf_counter() - t0
    reference = PoseEstimator(fast.model, search.model_copy(update={"mode": "reference",
                                                                    "reference_steps": budget.speed_reference_steps}))
    crops = tests.known_crops(fast.camera)
    fast.estimate_crops(crops[:1])  # warm-up (allocators, thread pools)
    fast_t, ref_t, fast_R, ref_R = [], [], [], []
    for i in range(len(crops)):
        for _ in range(budget.speed_repeats):
            t = time.perf_counter()
            hyps = fast.estimate_crops(crops[i:i + 1])
            fast_t.append(time.perf_counter() - t)
        fast_R.append(np.asarray(hyps[0][0].rotation))
        t = time.perf_counter()
        hyps = reference.estimate_crops(crops[i:i + 1], top_k=1)
        ref_t.append(time.perf_counter() - t)
        ref_R.append(np.asarray(hyps[0][0].rotation))
    fast_R, ref_R = np.stack(fast_R), np.stack(ref_R)
    R_gt = tests.rotations
    agree = np.degrees(geodesic_distance(fast_R, ref_R))
    fast_err = rotation_errors_deg(fast_R @ oracle_alignment(fast_R, R_gt), R_gt)
    ref_err = rotation_errors_deg(ref_R @ oracle_alignment(ref_R, R_gt), R_gt)
    f_s, r_s = spread(fast_t), spread(ref_t)
    results["pose_inference"] = {
        "fast_s_per_image": f_s, "reference_s_per_image": r_s,
        "fast_images_per_s": 1.0 / f_s["median"], "reference_images_per_s": 1.0 / r_s["median"],
        "speed_ratio": r_s["median"] / f_s["median"], "grid_build_s": grid_s,
        "grid_poses": int(fast.grid.num_poses),
        "images": len(crops), "fast_repeats": budget.speed_repeats, "reference_repeats": 1,
        "reference_steps": budget.speed_reference_steps, "fast_refine_steps": search.refine_steps,
        "top1_agreement_deg": spread(agree.tolist()),
        "acc30_oracle_alignment": {"fast": float(np.mean(fast_err < 30)), "reference": float(np.mean(ref_err < 30))},
        "model": {"image_size": fast.camera.image_size, "feature_stride": fast.camera.feature_stride,
                  "vertices": int(len(fast.model.vertices)), "d": int(fast.model.features.shape[-1])},
        "includes": "feature extraction (one encoder pass) + pose search, per image"}
    say(f"  fast {f_s['median']:.3f} s/image, reference {r_s['median']:.3f} s/image: "
        f"{results['pose_inference']['speed_ratio']:.1f}x")

    # --- training images/s: the train stage's own per-epoch rates (the first epoch warms up)
    train_cfg = params["train"]
    try:
        rates = json.loads((ws.stage_dir("train") / "run_info.json").read_text())["images_per_second_by_epoch"]
    except (OSError, ValueError, KeyError):
        rates = []
    timed = rates[1:] if len(rates) > 1 else rates
    results["training"] = {"images_per_s": spread(timed), "warm_up_epoch_images_per_s": rates[0] if rates else None,
                           "epochs": len(rates), "batch_size": train_cfg["batch_size"],
                           "image_size": train_cfg["image_size"], "encoder": train_cfg["encoder"], "d": train_cfg["d"],
                           "icosphere_subdivisions": train_cfg["icosphere_subdivisions"],
                           "visibility": train_cfg["visibility"], "source": "artifacts/train/run_info.json"}
    say(f"  training {results['training']['images_per_s'].get('median', float('nan')):.1f} images/s")

    say("rasteriser images/s")
    results["rasterizer"] = bench_rasterizer.measure(size=train_cfg["image_size"], faces=1000, batch=32,
                                                     repeats=max(3, budget.speed_repeats * 2))
    say("Zero-1-to-3 sampler overhead per step")
    results["sampler"] = bench_sampler.measure(views=84, steps=50, repeats=max(2, budget.speed_repeats))
    result = {"suite": "speed", "command": command, "date": _dt.date.today().isoformat(),
              "seconds": round(time.time() - started, 1), "budget": asdict(budget), "machine": machine(),
              "model_workspace": str(root), "torch_threads": torch.get_num_threads(), "results": results}
    write_result(out, "speed", result, speed_markdown(result), lambda p: speed_png(result, p))
    return result


def speed_markdown(result: dict[str, Any]) -> str:
    r = result["results"]
    p, t = r["pose_inference"], r["training"]
    lines = header("pipeline bench speed", result)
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
    plt = pyplot()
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

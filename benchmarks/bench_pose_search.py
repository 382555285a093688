"""Pose estimation per image: fast path (grid scoring + refinement) vs the NeMo-style reference (rasterised).

Two cases.

Real model (``--workspace DIR``): a workspace with a trained model (``artifacts/merge``: encoder.pt,
category_mesh.npz) and its test set (``artifacts/prepare``, with ground truth). The test crops and feature maps
are made exactly as ``stages.evaluate.run`` makes them (one encoder pass, shared by both modes, timed apart);
then, image by image and side by side, the fast mode as evaluate calls it (``PoseEstimator``: the evaluate
grid, top_k, refine_steps of the workspace's evaluate config, default azimuth step 7.5°, elevation −60..75°,
theta −45..45° step 7.5°, top-3, 30 refinement steps) and the reference mode as evaluate calls it (the same
``PoseEstimator``: ``estimate_pose_reference`` with NeMo's defaults, 144 initial poses, 300 Adam steps,
lr 0.05). Accuracy: evaluate's zero-annotation protocol (``stages.evaluate.zero_annotation``: one image, drawn
by the seed, aligns the frame and is left out). ``--ref-images N`` runs the reference on the first N images only
(stated in the output; the fast mode's metrics on the same subset are printed too). The workspace is only read.

    python benchmarks/bench_pose_search.py --workspace /path/to/ws [--repeats 5] [--ref-images 40] [--json out.json]

Synthetic case (default): icosphere K = 642 (subdivisions 3, radius 0.55) with random unit features (d = 128), a
128-px virtual camera, feature maps of 32×32 (stride 4) or 16×16 (stride 8) made by splatting each visible
vertex's feature at its projection (``pose_search.synthetic_feature_map``) plus per-cell Gaussian noise, at
random poses of the synthetic world (a ∈ [0, 360), e ∈ [−10, 40], θ ∈ [−10, 10] degrees).

    python benchmarks/bench_pose_search.py [--cases 10] [--repeats 3] [--feature-size 32] [--json out.json]

Fast: ``estimate_pose`` (similarity maps, 12,168-pose grid 72 az × 13 el × 13 θ searched coarse to fine, gradient
refinement of the coarse grid's local maxima; ``--fast-method dense`` for the former dense path). The grid is built
once (its time is reported separately, it does not depend on the image). Reference: ``estimate_pose_reference``
(144 initial poses by rasterised loss, 300 Adam steps lr 0.05).

Times are wall-clock seconds per image (after one warm-up): for the fast mode the median of ``--repeats`` runs of
each image, then median and spread over images. Set ``--threads 1`` (or OMP_WAIT_POLICY=PASSIVE) on a busy shared
machine for steadier numbers; both modes always run under the same setting.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch
import trimesh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run as a script from a checkout

from benchmarks.dense_search import estimate_pose_dense  # noqa: E402
from benchmarks.synthetic_maps import synthetic_feature_map  # noqa: E402
from meshpose.geometry.pose import geodesic_distance, pascal_pose_to_rotmat  # noqa: E402
from meshpose.inference.grid import PoseGrid  # noqa: E402
from meshpose.inference.reference import estimate_pose_reference  # noqa: E402
from meshpose.inference.search import estimate_pose  # noqa: E402
from meshpose.model.camera import VirtualCamera  # noqa: E402


def make_case(rng: np.random.Generator, vertices, features, camera, noise: float, seed: int):
    """(true rotation (3, 3), feature map (d, h, w)) at a random pose of the synthetic world."""
    a, e, t = rng.uniform(0, 360), rng.uniform(-10, 40), rng.uniform(-10, 10)
    R = pascal_pose_to_rotmat(np.radians(a), np.radians(e), np.radians(t))
    fm = synthetic_feature_map(vertices, features, camera, R, seed=seed)
    if noise > 0:
        g = torch.Generator().manual_seed(10_000 + seed)
        fm = torch.nn.functional.normalize(fm + noise * torch.randn(fm.shape, generator=g) / np.sqrt(fm.shape[0]),
                                           dim=0)
    return R, fm, (a, e, t)


def timed(fn):
    start = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - start


def summary(times: list[float]) -> dict:
    q = np.percentile(times, [25, 75])
    return {"median_s": statistics.median(times), "p25_s": float(q[0]), "p75_s": float(q[1]),
            "min_s": min(times), "max_s": max(times), "n": len(times)}


def accuracy(errors_deg: list[float]) -> dict:
    e = np.asarray(errors_deg)
    return {"median_deg": float(np.median(e)), "max_deg": float(e.max()), "mean_deg": float(e.mean()),
            "acc_2deg": float(np.mean(e < 2)), "acc_5deg": float(np.mean(e < 5)), "acc10": float(np.mean(e < 10)),
            "acc30": float(np.mean(e < 30))}


def _evaluate_settings(ws_root: Path) -> tuple[dict, dict]:
    """(base, evaluate) config sections the workspace's evaluate stage ran with (its manifest), else {}."""
    manifest = ws_root / "artifacts" / "evaluate" / "manifest.json"
    if manifest.exists():
        config = json.loads(manifest.read_text()).get("config", {})
        return config.get("base", {}), config.get("evaluate", {})
    return {}, {}


def run_workspace(args) -> None:
    """Fast vs reference, side by side, on a workspace's trained model and test crops (module docstring)."""
    from meshpose.inference.model import load_category_model
    from meshpose.inference.predictor import PoseEstimator, SearchSettings
    from meshpose.model.trainer import extract_features
    from stages.base import BaseConfig, Workspace
    from stages.catalog.test_split import TestSet, test_set
    from stages.evaluate import zero_annotation

    ws = Workspace(args.workspace.resolve())
    base_params, eval_params = _evaluate_settings(ws.root)
    base = BaseConfig(**{k: v for k, v in base_params.items() if k in BaseConfig.model_fields})
    cfg = SearchSettings.from_section(eval_params)
    repeats = 5 if args.repeats is None else args.repeats

    t0 = time.perf_counter()
    tests = test_set(ws, base.category, eval_params.get("max_images"))
    model = load_category_model(ws.stage_dir("merge"))
    camera = model.camera
    crops = tests.known_crops(camera)
    load_s = time.perf_counter() - t0
    n = len(crops)
    n_ref = n if args.ref_images <= 0 else min(args.ref_images, n)

    encoder_s = timed(lambda: extract_features(model.encoder, crops, batch_size=16))[1]        # warm-up
    maps, encoder_s = timed(lambda: extract_features(model.encoder, crops, batch_size=16))
    estimator, grid_s = timed(lambda: PoseEstimator(model, cfg.model_copy(update={"mode": "fast"})))
    _, first_s = timed(lambda: estimator.estimate_maps(maps[:1]))       # builds (and caches) the search tables
    ref_estimator = PoseEstimator(model, cfg.model_copy(update={"mode": "reference"}), crop_fit=0.78)

    def reference(i):        # as evaluate's reference mode: NeMo's defaults
        return ref_estimator.estimate_maps(maps[i:i + 1])[0]

    reference(0)                                                                   # warm-up
    fast_hyps, ref_hyps, fast_times, ref_times = [], [], [], []
    for i in range(n):                              # side by side: both modes on the same image, one after the other
        runs = []
        for _ in range(repeats):
            hyps, dt = timed(lambda i=i: estimator.estimate_maps(maps[i:i + 1])[0])
            runs.append(dt)
        fast_hyps.append(hyps)
        fast_times.append(statistics.median(runs))
        if i < n_ref:
            hyps, dt = timed(lambda i=i: reference(i))
            ref_hyps.append(hyps)
            ref_times.append(dt)
        print(f"  image {i + 1}/{n}: fast {fast_times[-1] * 1e3:.1f} ms"
              + (f", reference {ref_times[-1]:.2f} s" if i < n_ref else ""), file=sys.stderr, flush=True)

    def protocol(hyps, count):
        metrics = zero_annotation(TestSet(tests.category, tests.images[:count]), hyps[:count], base.seed)[0]
        return {"images": count, "acc30": metrics.acc30, "acc10": metrics.acc10, "median_deg": metrics.median_deg,
                "acc30_top3": metrics.acc30_top3, "scored": metrics.count, "aligner_image": metrics.aligner_image}

    fast_all, fast_sub, ref_sub = protocol(fast_hyps, n), protocol(fast_hyps, n_ref), protocol(ref_hyps, n_ref)
    fast_t, fast_t_sub, ref_t = summary(fast_times), summary(fast_times[:n_ref]), summary(ref_times)
    result = {
        "workspace": str(ws.root),
        "images": n, "reference_images": n_ref,
        "fast": {"time": fast_t, "time_on_reference_images": fast_t_sub, "zero_annotation": fast_all,
                 "zero_annotation_on_reference_images": fast_sub},
        "reference": {"time": ref_t, "zero_annotation": ref_sub},
        "speed_ratio_median": ref_t["median_s"] / fast_t_sub["median_s"],
        "speed_ratio_total": sum(ref_times) / sum(fast_times[:n_ref]),
        "encoder_s_per_image": encoder_s / n,
        "speed_ratio_with_encoder": (ref_t["median_s"] + encoder_s / n) / (fast_t_sub["median_s"] + encoder_s / n),
        "grid_build_s": grid_s, "first_fast_call_s": first_s, "load_s": load_s,
        "grid_poses": estimator.grid.num_poses,
        "config": {"fast": {"azimuth_step_deg": cfg.azimuth_step_deg, "elevation_deg": list(cfg.elevation_deg),
                            "theta_deg": list(cfg.theta_deg), "top_k": cfg.top_k, "refine_steps": cfg.refine_steps,
                            "repeats": repeats},
                   "reference": {"initial_poses": 144, "steps": 300, "lr": 0.05, "repeats": 1},
                   "camera": {"image_size": camera.image_size, "focal_px": camera.focal_px,
                              "distance": camera.distance, "feature_stride": camera.feature_stride},
                   "mesh_vertices": int(len(model.vertices)), "feature_dim": int(model.features.shape[1]),
                   "seed": base.seed, "category": base.category},
        "torch_threads": torch.get_num_threads(),
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", ""),
        "torch_version": torch.__version__,
        "machine": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
    }
    subset_note = "all images" if n_ref == n else f"the first {n_ref} of the {n} images (fast: same subset)"
    print(f"pose search on {ws.root}: {n} test images, feature maps {tuple(maps.shape[1:])}, mesh K="
          f"{len(model.vertices)}, torch threads {result['torch_threads']}, OMP_WAIT_POLICY="
          f"{result['omp_wait_policy'] or 'unset'}")
    print(f"fast: evaluate grid {estimator.grid.num_poses} poses (built once in {grid_s:.2f} s; first call with "
          f"search tables {first_s:.2f} s), top_k {cfg.top_k}, refine_steps {cfg.refine_steps}, {repeats} runs/image; "
          f"reference: NeMo defaults (144 initial poses, 300 Adam steps, lr 0.05), 1 run/image on {subset_note}")
    print(f"shared encoder pass (not in the times below): {encoder_s / n * 1e3:.1f} ms/image")
    print("| mode | images | s/image median | p25–p75 | min–max | acc30 | acc10 | median err ° | acc30 top-3 |")
    print("|---|---|---|---|---|---|---|---|---|")
    rows = [("fast", fast_t, fast_all)]
    if n_ref != n:
        rows.append(("fast (reference's images)", fast_t_sub, fast_sub))
    rows.append(("reference (NeMo-style)", ref_t, ref_sub))
    for name, t, m in rows:
        print(f"| {name} | {m['images']} | {t['median_s']:.4f} | {t['p25_s']:.4f}–{t['p75_s']:.4f} | "
              f"{t['min_s']:.4f}–{t['max_s']:.4f} | {m['acc30']:.3f} | {m['acc10']:.3f} | {m['median_deg']:.2f} | "
              f"{m['acc30_top3']:.3f} |")
    print(f"zero-annotation: aligner image {ref_sub['aligner_image']} (left out: {ref_sub['scored']} images scored)")
    print(f"speed ratio (reference / fast, per-image medians, same images): {result['speed_ratio_median']:.0f}x; "
          f"total time ratio {result['speed_ratio_total']:.0f}x; "
          f"including the shared encoder pass: {result['speed_ratio_with_encoder']:.0f}x")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cases", type=int, default=10, help="synthetic images (random poses)")
    parser.add_argument("--repeats", type=int, default=None, help="fast-path runs per image (3; workspace: 5)")
    parser.add_argument("--ref-repeats", type=int, default=1, help="timed runs of the reference per image")
    parser.add_argument("--feature-size", type=int, default=32, choices=[16, 32], help="feature map side")
    parser.add_argument("--d", type=int, default=128, help="feature dimension")
    parser.add_argument("--noise", type=float, default=0.5, help="per-cell feature noise (relative)")
    parser.add_argument("--ref-steps", type=int, default=300, help="Adam steps of the reference")
    parser.add_argument("--refine-steps", type=int, default=40, help="Adam steps of the fast path")
    parser.add_argument("--top-k", type=int, default=3, help="hypotheses of the fast path")
    parser.add_argument("--device", default="cpu", help="torch device (cpu, cuda)")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: keep torch's default)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--fast-method", default="fast", choices=["fast", "dense"], help="estimate_pose method")
    parser.add_argument("--workspace", type=Path, default=None,
                        help="benchmark the trained model and test images of this workspace (read only)")
    parser.add_argument("--ref-images", type=int, default=0,
                        help="workspace: run the reference on the first N test images only (0: all)")
    parser.add_argument("--json", type=Path, default=None, help="write the results as JSON here")
    args = parser.parse_args()
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    if args.workspace is not None:
        run_workspace(args)
        return
    args.repeats = 3 if args.repeats is None else args.repeats
    device = torch.device(args.device)

    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.55)
    vertices = torch.tensor(sphere.vertices, dtype=torch.float32)
    faces = torch.tensor(sphere.faces, dtype=torch.int64)
    gen = torch.Generator().manual_seed(args.seed)
    features = torch.nn.functional.normalize(torch.randn(len(vertices), args.d, generator=gen), dim=-1)
    camera = VirtualCamera(image_size=128, feature_stride=128 // args.feature_size)

    grid, grid_s = timed(lambda: PoseGrid.build(vertices, camera, device=device))
    rng = np.random.default_rng(args.seed)
    cases = [make_case(rng, vertices, features, camera, args.noise, seed=i) for i in range(args.cases)]
    V_dev, F_dev, faces_dev = vertices.to(device), features.to(device), faces.to(device)

    search = estimate_pose_dense if args.fast_method == "dense" else estimate_pose

    def fast(fm):
        return search(fm.to(device), V_dev, F_dev, camera, grid, top_k=args.top_k, refine_steps=args.refine_steps)

    def reference(fm):
        return estimate_pose_reference(fm.to(device), V_dev, faces_dev, F_dev, camera, steps=args.ref_steps)

    fast(cases[0][1])                                                  # warm-up (allocators, thread pools)
    reference(cases[0][1])
    fast_times, ref_times, fast_err, ref_err, rows = [], [], [], [], []
    for i, (R, fm, pose) in enumerate(cases):
        for _ in range(args.repeats):
            hyps, dt = timed(lambda fm=fm: fast(fm))
            fast_times.append(dt)
        for _ in range(args.ref_repeats):
            ref, dt = timed(lambda fm=fm: reference(fm))
            ref_times.append(dt)
        fe = float(np.degrees(geodesic_distance(hyps[0].rotation, R)))
        re = float(np.degrees(geodesic_distance(ref[0].rotation, R)))
        fast_err.append(fe)
        ref_err.append(re)
        rows.append({"case": i, "pose_deg": [round(x, 2) for x in pose], "fast_err_deg": fe, "ref_err_deg": re})

    result = {
        "fast": {"time": summary(fast_times), "accuracy": accuracy(fast_err)},
        "reference": {"time": summary(ref_times), "accuracy": accuracy(ref_err)},
        "speed_ratio_median": statistics.median(ref_times) / statistics.median(fast_times),
        "grid_build_s": grid_s,
        "grid_poses": grid.num_poses,
        "cases": rows,
        "config": {"K": len(vertices), "d": args.d, "feature_size": args.feature_size, "image_size": 128,
                   "noise": args.noise, "ref_steps": args.ref_steps, "refine_steps": args.refine_steps,
                   "top_k": args.top_k, "device": str(device), "repeats": args.repeats,
                   "ref_repeats": args.ref_repeats, "seed": args.seed, "fast_method": args.fast_method},
        "torch_threads": torch.get_num_threads(),
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", ""),
        "torch_version": torch.__version__,
        "machine": platform.processor() or platform.machine(),
        "cuda_device": torch.cuda.get_device_name(0) if device.type == "cuda" else "",
    }
    f, r = result["fast"], result["reference"]
    print(f"pose search, K={len(vertices)}, d={args.d}, feature map {args.feature_size}x{args.feature_size}, "
          f"{args.cases} cases, device {device}, torch threads {result['torch_threads']}; "
          f"grid {grid.num_poses} poses built once in {grid_s:.2f} s")
    print("| mode | s/image median | p25–p75 | min–max | median err ° | max err ° | acc@2° | acc@5° |")
    print("|---|---|---|---|---|---|---|---|")
    for name, m in (("fast (grid + refine)", f), ("reference (NeMo-style)", r)):
        t, a = m["time"], m["accuracy"]
        print(f"| {name} | {t['median_s']:.3f} | {t['p25_s']:.3f}–{t['p75_s']:.3f} | {t['min_s']:.3f}–{t['max_s']:.3f} "
              f"| {a['median_deg']:.2f} | {a['max_deg']:.2f} | {a['acc_2deg']:.2f} | {a['acc_5deg']:.2f} |")
    print(f"speed ratio (reference / fast, medians): {result['speed_ratio_median']:.1f}x")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()

"""Throughput of the pure-torch rasteriser: images/s for batches of a ~1000-face mesh at random PASCAL poses.

    python benchmarks/bench_rasterizer.py --size 128 --faces 1000 --batch 32 --repeats 5 --json out.json

On a machine shared with other busy processes, torch's OpenMP threads spin-wait at every op and lose most of
their time; ``OMP_WAIT_POLICY=PASSIVE`` (or ``--threads 1``) gives steadier numbers there. The JSON records it.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path

import numpy as np
import torch
import trimesh

from meshpose.geometry.pose import pascal_pose_to_extrinsics
from meshpose.render import render_mesh


def make_mesh(target_faces: int) -> tuple[np.ndarray, np.ndarray]:
    """Icosphere with the face count closest to ``target_faces`` (20·4^s), stretched like a car (unit length)."""
    subdivisions = int(np.argmin([abs(20 * 4**s - target_faces) for s in range(7)]))
    mesh = trimesh.creation.icosphere(subdivisions=subdivisions)
    vertices = mesh.vertices * np.array([0.25, 0.5, 0.18])
    return vertices.astype(np.float32), mesh.faces.astype(np.int64)


def random_poses(rng: np.random.Generator, batch: int, distance: float) -> tuple[np.ndarray, np.ndarray]:
    azimuth = rng.uniform(0, 2 * np.pi, batch)
    elevation = np.deg2rad(rng.uniform(-10, 40, batch))
    theta = np.deg2rad(rng.uniform(-10, 10, batch))
    R, t = pascal_pose_to_extrinsics(azimuth, elevation, theta, np.full(batch, distance))
    return R.astype(np.float32), t.astype(np.float32)


def measure(size: int = 128, faces: int = 1000, batch: int = 32, repeats: int = 5, distance: float = 2.0,
            threads: int = 0) -> dict:
    """Time ``repeats`` batches (after one warm-up) of ``batch`` renders of a ~``faces``-face mesh at ``size`` px;
    returns the rates (images/s), CPU time per image and the settings."""
    if threads > 0:
        torch.set_num_threads(threads)
    vertices, mesh_faces = make_mesh(faces)
    focal, principal = 1.5 * size, (size / 2, size / 2)
    rng = np.random.default_rng(0)
    rates, cpu_ms, coverage = [], [], []
    for i in range(repeats + 1):
        R, t = random_poses(rng, batch, distance)
        start, start_cpu = time.perf_counter(), time.process_time()
        out = render_mesh(vertices, mesh_faces, R, t, focal, principal, (size, size))
        elapsed, elapsed_cpu = time.perf_counter() - start, time.process_time() - start_cpu
        if i > 0:  # the first batch warms up allocators and thread pools
            rates.append(batch / elapsed)
            cpu_ms.append(1000.0 * elapsed_cpu / batch)
            coverage.append(float(out.mask.float().mean()))
    return {
        "images_per_s_median": statistics.median(rates),
        "images_per_s_min": min(rates),
        "images_per_s_max": max(rates),
        "ms_per_image_median": 1000.0 / statistics.median(rates),
        # CPU time of this process, all threads, OpenMP spin-waiting included (it balloons on a busy machine).
        "cpu_ms_per_image_median": statistics.median(cpu_ms),
        "size": size,
        "faces": int(len(mesh_faces)),
        "batch": batch,
        "repeats": repeats,
        "mask_coverage_mean": statistics.mean(coverage),
        "torch_threads": torch.get_num_threads(),
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", ""),
        "torch_version": torch.__version__,
        "machine": platform.processor() or platform.machine(),
    }


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", type=int, default=128, help="image side in pixels")
    parser.add_argument("--faces", type=int, default=1000, help="approximate face count of the icosphere")
    parser.add_argument("--batch", type=int, default=32, help="images per render_mesh call")
    parser.add_argument("--repeats", type=int, default=5, help="timed batches (after one warm-up)")
    parser.add_argument("--distance", type=float, default=2.0,
                        help="camera distance; the object is 1 long, so the default spans ~3/4 of the image")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: keep torch's default)")
    parser.add_argument("--json", type=Path, default=None, help="write the results as JSON here")
    args = parser.parse_args(argv)
    result = measure(args.size, args.faces, args.batch, args.repeats, args.distance, args.threads)
    print(
        f"rasterizer {args.size}x{args.size}, {result['faces']} faces, batch {args.batch}, {args.repeats} repeats, "
        f"torch threads {result['torch_threads']}: "
        f"{result['images_per_s_median']:.1f} images/s median "
        f"(min {result['images_per_s_min']:.1f}, max {result['images_per_s_max']:.1f}), "
        f"{result['cpu_ms_per_image_median']:.2f} CPU-ms/image, mask coverage {result['mask_coverage_mean']:.2f}"
    )
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()

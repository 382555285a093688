"""Zero-1-to-3 sampler overhead per DDIM step, excluding the ONNX calls.

Runs ``Zero123OnnxGenerator.denoise`` for ``--views`` views (default 84, batch 2·84 per UNet call) with zero-cost
stub sessions (the UNet stub returns a preallocated array), so what is timed is everything the sampler does
per step besides the model: filling the UNet input, classifier-free guidance, the DDIM update.
Prints the median and spread over all steps of all repeats; ``--json PATH`` writes them.

    python benchmarks/bench_sampler.py [--views 84] [--steps 50] [--repeats 5] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from meshpose.backends.zero123 import ZERO123_FILES, Zero123OnnxGenerator

SCHEDULER = {"_class_name": "DDIMScheduler", "beta_end": 0.012, "beta_schedule": "scaled_linear",
             "beta_start": 0.00085, "clip_sample": False, "num_train_timesteps": 1000,
             "prediction_type": "epsilon", "set_alpha_to_one": False, "steps_offset": 1}


class StubSession:
    """Zero-cost session: declared inputs/outputs, ``run`` returns a preallocated output."""

    def __init__(self, inputs: dict, outputs: dict):
        self._in = [SimpleNamespace(name=n, shape=s, type=t) for n, (s, t) in inputs.items()]
        self._out = [SimpleNamespace(name=n, shape=s, type="tensor(float)") for n, s in outputs.items()]
        self.cache: dict = {}

    def get_inputs(self):
        return self._in

    def get_outputs(self):
        return self._out

    def run(self, names, feeds):
        b = next(iter(feeds.values())).shape[0] if feeds else 1
        key = (tuple(names), b)
        if key not in self.cache:
            rng = np.random.default_rng(0)
            self.cache[key] = [rng.standard_normal([b if isinstance(d, str) else d for d in o.shape],
                                                   dtype=np.float32) * 0.1
                               for o in self._out if o.name in names]
        return self.cache[key]


def stub_sessions(timestep: str) -> dict:
    f = "tensor(float)"
    ts = ([], f) if timestep == "float" else (["B"], "tensor(int64)")
    return {
        "image_encoder/model.onnx": StubSession({"pixel_values": (["B", 3, 224, 224], f)},
                                                {"image_embeds": ["B", 768]}),
        "cc_projection/model.onnx": StubSession({"embeds_and_pose": (["B", 1, 772], f)},
                                                {"encoder_hidden_states": ["B", 1, 768]}),
        "vae_encoder/model.onnx": StubSession({"sample": (["B", 3, 256, 256], f)},
                                              {"latent_parameters": ["B", 8, 32, 32]}),
        "unet/model.onnx": StubSession({"sample": (["B", 8, 32, 32], f), "timestep": ts,
                                        "encoder_hidden_states": (["B", 1, 768], f)}, {"out_sample": ["B", 4, 32, 32]}),
        "vae_decoder/model.onnx": StubSession({"latent_sample": (["B", 4, 32, 32], f)}, {"sample": ["B", 3, 256, 256]}),
    }


def measure(views: int = 84, steps: int = 50, repeats: int = 5, timestep: str = "int64") -> dict:
    """The sampler's overhead per DDIM step (ms) over ``repeats`` runs of ``steps`` steps for ``views`` views, with
    zero-cost stub sessions."""
    a = SimpleNamespace(views=views, steps=steps, repeats=repeats, timestep=timestep)
    assert set(stub_sessions("float")) == set(ZERO123_FILES)
    with tempfile.TemporaryDirectory() as tmp:
        (Path(tmp) / "scheduler").mkdir()
        (Path(tmp) / "scheduler/scheduler_config.json").write_text(json.dumps(SCHEDULER))
        gen = Zero123OnnxGenerator(tmp, steps=a.steps, sessions=stub_sessions(a.timestep))
    rng = np.random.default_rng(0)
    image_latent = rng.standard_normal((1, 4, 32, 32), dtype=np.float32)
    cond = rng.standard_normal((a.views, 1, 768), dtype=np.float32)
    per_step, loops = [], []
    gen.denoise(image_latent, cond, gen.initial_noise(a.views, (32, 32), 0), max_steps=2)  # warm-up
    for r in range(a.repeats):
        t0 = time.perf_counter()
        gen.denoise(image_latent, cond, gen.initial_noise(a.views, (32, 32), r))
        loops.append(time.perf_counter() - t0)
        per_step.extend(gen.last_timing.per_step_overhead_s)
    ms = 1e3 * np.asarray(per_step)
    loop_ms = 1e3 * np.asarray(loops) / a.steps
    result = {
        "benchmark": "zero123 sampler overhead per step (excluding ONNX calls, stub sessions)",
        "views": a.views, "unet_batch": 2 * a.views, "steps": a.steps, "repeats": a.repeats,
        "timestep": a.timestep,
        "overhead_ms_per_step": {"median": float(np.median(ms)), "p10": float(np.percentile(ms, 10)),
                                 "p90": float(np.percentile(ms, 90)), "min": float(ms.min()), "max": float(ms.max())},
        "whole_loop_ms_per_step_with_stub": {"median": float(np.median(loop_ms)), "min": float(loop_ms.min()),
                                             "max": float(loop_ms.max())},
        "budget_ms": 5.0,
        "machine": {"platform": platform.platform(), "python": platform.python_version(),
                    "cpus": os.cpu_count(), "numpy": np.__version__},
        "date": time.strftime("%Y-%m-%d"),
    }
    return result


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--views", type=int, default=84)
    p.add_argument("--steps", type=int, default=50)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--timestep", choices=["float", "int64"], default="int64")
    p.add_argument("--json", type=Path, default=None)
    a = p.parse_args(argv)
    result = measure(a.views, a.steps, a.repeats, a.timestep)
    o = result["overhead_ms_per_step"]
    print(f"sampler overhead per step, {a.views} views (UNet batch {2 * a.views}), {a.steps} steps × {a.repeats}: "
          f"median {o['median']:.3f} ms (p10 {o['p10']:.3f}, p90 {o['p90']:.3f}, max {o['max']:.3f}); "
          f"whole loop with stub {result['whole_loop_ms_per_step_with_stub']['median']:.3f} ms/step; budget 5 ms")
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()

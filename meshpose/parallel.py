"""Map a computation over items in this process or on Ray actors, one model per actor.

``make_compute()`` builds the computation once (an ONNX session, a renderer); ``compute(item, path)`` writes the
item's output to ``path`` and returns a JSON-able summary. On Ray, each actor (one per free CPU, or per GPU when
``wants_gpu`` and the cluster has GPUs, so onnxruntime picks its CUDA provider:
:func:`meshpose.backends.onnx_session.choose_providers`) builds the computation once and applies it to item after
item (``ray.util.ActorPool``). A worker that dies is restarted by Ray and its item retried. Actors read and write
the paths they are given, so on a cluster of several machines those paths must be on a file system every node
mounts at the same place, and every node must have this project installed.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

Computation = Callable[[Any, Path], Any]
"""``compute(item, path)``: writes the item's output to ``path`` atomically and returns a JSON-able summary."""

# Ray reports usage statistics over the network unless told not to; nothing here may reach a network.
OFFLINE_ENV = {"RAY_USAGE_STATS_ENABLED": "0"}
SOURCE_ROOT = Path(__file__).resolve().parent.parent  # the folder holding meshpose/ (and stages/ in a checkout)


def compute_all(make_compute: Callable[[], Computation], jobs: Sequence[tuple[int, Any, Path]], on_ray: bool = False,
                ray_address: str | None = None, actors: int = 0, wants_gpu: bool = False,
                ) -> Iterator[tuple[int, Any]]:
    """Run ``make_compute()(item, path)`` for each job ``(index, item, path)``; yield ``(index, summary)`` as each
    finishes (in job order here, in any order on Ray). ``ray_address``: None starts a local Ray (unless this process
    is connected already), 'auto' or 'ray://HOST:PORT' joins a cluster; ``actors``: 0 = as many as the cluster's
    free CPUs (GPUs) allow. An error of a computation stops the run."""
    if not jobs:
        return
    if not on_ray:
        compute = make_compute()
        for index, item, path in jobs:
            yield index, compute(item, path)
        return
    yield from _on_ray(make_compute, jobs, ray_address, actors, wants_gpu)


class _ObjectWorker:
    """A Ray actor: the computation, built once, applied to item after item."""

    def __init__(self, make_compute: Callable[[], Computation]):
        self._compute = make_compute()

    def compute(self, index: int, item: Any, path: Path) -> tuple[int, Any]:
        return index, self._compute(item, path)


def _on_ray(make_compute: Callable[[], Computation], jobs: Sequence[tuple[int, Any, Path]],
            ray_address: str | None, actors: int, wants_gpu: bool) -> Iterator[tuple[int, Any]]:
    ray = _import_ray()
    started_here = connect(ray_address)
    pool_actors = []
    try:
        gpus = wants_gpu and ray.cluster_resources().get("GPU", 0) >= 1
        resource = "GPU" if gpus else "CPU"
        free = int(ray.available_resources().get(resource, 1))
        count = max(1, min(actors or free, len(jobs)))
        worker = ray.remote(_ObjectWorker).options(
            num_cpus=0 if gpus else 1, num_gpus=1 if gpus else 0,
            # a worker that dies (killed, out of memory) is restarted and its objects retried
            max_restarts=3, max_task_retries=3)
        # the factory goes to each actor by value: a restarted actor must find its arguments again
        pool_actors = [worker.remote(make_compute) for _ in range(count)]
        pool = ray.util.ActorPool(pool_actors)
        yield from pool.map_unordered(lambda actor, job: actor.compute.remote(*job), list(jobs))
    finally:
        for actor in pool_actors:
            ray.kill(actor)
        if started_here:
            ray.shutdown()


def _import_ray():
    os.environ.update(OFFLINE_ENV)
    try:
        import ray
        import ray.util
    except ImportError:
        raise ModuleNotFoundError("running on Ray needs Ray: pip install 'meshpose[ray]'") from None
    return ray


def connect(ray_address: str | None = None) -> bool:
    """Connect to (or start, for None) the Ray cluster ``ray_address`` names, unless this process already is;
    returns whether this call connected (and so should disconnect)."""
    ray = _import_ray()
    if ray.is_initialized():
        return False
    env = dict(OFFLINE_ENV)
    if ray_address is None:  # a local Ray: its workers import this source tree, installed or not
        env["PYTHONPATH"] = os.pathsep.join(p for p in (str(SOURCE_ROOT), os.environ.get("PYTHONPATH", "")) if p)
    ray.init(address=ray_address, include_dashboard=False, logging_level=logging.WARNING,
             log_to_driver=True, runtime_env={"env_vars": env})
    return True

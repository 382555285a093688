"""Where a stage's per-object computations run: in this process (``local``) or on Ray actors (``ray``).

The ``executor`` params section changes where objects are computed, never what: no DVC stage tracks it and no
config hash includes it, so switching executors reruns nothing and a stage's artifacts are byte-identical either
way (tests/stages/test_executor_ray.py). :func:`stages.base.map_objects` decides what is to be done, writes the
done-markers and reports progress; this module only runs the computations.

On Ray, one actor per free CPU (or GPU, see below) builds the stage's computation once — its ONNX session, its
emulator — and computes object after object with it (``ray.util.ActorPool``). A killed worker is restarted by Ray
and its object retried; a killed driver leaves the finished objects' markers, and the next run resumes after
them. Every actor reads its inputs from and writes its output to the workspace, so on a cluster of several
machines the workspace must be on a file system every node mounts at the same path, and every node must have
this project installed.

GPUs: a stage whose computation runs an ONNX model (``needs_gpu``) asks each actor for one GPU when the cluster has
GPUs and ``base.device`` is not ``cpu``; onnxruntime then picks the CUDA provider
(:func:`meshpose.backends.onnx_session.choose_providers`). Everything else asks for one CPU.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any, ClassVar, Literal

from pydantic import Field

from stages.base import ItemRejected, StageConfig

Computation = Callable[[Any, Path], Any]
"""``compute(item, path)``: writes the item's output to ``path`` atomically and returns a JSON-able summary, or
raises :class:`~stages.base.ItemRejected`."""

# Ray reports usage statistics over the network unless told not to; nothing here may reach a network.
OFFLINE_ENV = {"RAY_USAGE_STATS_ENABLED": "0"}


class ExecutorConfig(StageConfig):
    """params.yaml `executor`: where per-object work runs (segment, generate, superres). Tracked by no DVC stage."""

    SECTION: ClassVar[str] = "executor"
    kind: Literal["local", "ray"] = Field(
        "local", description="'local': in the stage's process; 'ray': one Ray actor per free CPU (or GPU for an "
                             "ONNX model), each building its model once (pip install meshpose[ray])")
    ray_address: str | None = Field(
        None, description="ray: null starts a local Ray on this machine; 'auto' joins the cluster `ray start` "
                          "made here; 'ray://HOST:10001' a remote cluster through Ray Client")
    actors: int = Field(0, ge=0, description="ray: how many actors; 0 = as many as the cluster's free CPUs "
                                             "(GPUs for ONNX stages) allow")


def compute_objects(make_compute: Callable[[], Computation], jobs: Sequence[tuple[int, Any, Path]],
                    settings: ExecutorConfig, needs_gpu: bool = False, device: str = "auto",
                    ) -> Iterator[tuple[int, Any]]:
    """Run ``make_compute()(item, path)`` for each job ``(index, item, path)``; yield ``(index, summary)`` as each
    finishes (in any order on Ray). An :class:`~stages.base.ItemRejected` becomes the summary
    ``{"rejected": reason}``; any other error stops the run and names the item."""
    if not jobs:
        return
    if settings.kind == "local":
        compute = make_compute()
        for index, item, path in jobs:
            yield index, _summary(compute, item, path)
        return
    yield from _on_ray(make_compute, jobs, settings, needs_gpu and device != "cpu")


def _summary(compute: Computation, item: Any, path: Path) -> Any:
    try:
        return compute(item, path)
    except ItemRejected as rejected:
        return {"rejected": rejected.reason}


class _ObjectWorker:
    """A Ray actor: the stage's computation, built once, applied to object after object."""

    def __init__(self, make_compute: Callable[[], Computation]):
        self._compute = make_compute()

    def compute(self, index: int, item: Any, path: Path) -> tuple[int, Any]:
        return index, _summary(self._compute, item, path)


def _on_ray(make_compute: Callable[[], Computation], jobs: Sequence[tuple[int, Any, Path]],
            settings: ExecutorConfig, wants_gpu: bool) -> Iterator[tuple[int, Any]]:
    ray = _import_ray()
    started_here = connect(settings)
    actors = []
    try:
        gpus = wants_gpu and ray.cluster_resources().get("GPU", 0) >= 1
        resource = "GPU" if gpus else "CPU"
        free = int(ray.available_resources().get(resource, 1))
        count = max(1, min(settings.actors or free, len(jobs)))
        worker = ray.remote(_ObjectWorker).options(
            num_cpus=0 if gpus else 1, num_gpus=1 if gpus else 0,
            # a worker that dies (killed, out of memory) is restarted and its objects retried
            max_restarts=3, max_task_retries=3)
        # the factory goes to each actor by value: a restarted actor must find its arguments again
        actors = [worker.remote(make_compute) for _ in range(count)]
        pool = ray.util.ActorPool(actors)
        yield from pool.map_unordered(lambda actor, job: actor.compute.remote(*job), list(jobs))
    finally:
        for actor in actors:
            ray.kill(actor)
        if started_here:
            ray.shutdown()


def _import_ray():
    os.environ.update(OFFLINE_ENV)
    try:
        import ray
        import ray.util
    except ImportError:
        raise ModuleNotFoundError("executor.kind = 'ray' needs Ray: pip install 'meshpose[ray]'") from None
    return ray


def connect(settings: ExecutorConfig) -> bool:
    """Connect to (or start) the Ray cluster ``settings.ray_address`` names, unless this process already is;
    returns whether this call connected (and so should disconnect)."""
    ray = _import_ray()
    if ray.is_initialized():
        return False
    env = dict(OFFLINE_ENV)
    if settings.ray_address is None:  # a local Ray: its workers import this source tree, installed or not
        from stages.registry import SOURCE_ROOT

        env["PYTHONPATH"] = os.pathsep.join(p for p in (str(SOURCE_ROOT), os.environ.get("PYTHONPATH", "")) if p)
    ray.init(address=settings.ray_address, include_dashboard=False, logging_level=logging.WARNING,
             log_to_driver=True, runtime_env={"env_vars": env})
    return True

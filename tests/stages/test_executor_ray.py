"""`executor.kind = ray` (stages.base.map_objects over meshpose.parallel): the per-object stages on a local Ray
with 2 CPUs give the local executor's artifacts byte for byte, survive a killed worker, and resume after a killed
driver without redoing finished objects.

The driver test comes first: it starts its own Ray in a subprocess, before this process starts the Ray the
other tests share (``ray_cluster``).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "reliability"))
from reliability_helpers import (  # noqa: E402
    identity,
    run_stages,
    subprocess_env,
    visible_files,
    write_workspace_params,
)

ray = pytest.importorskip("ray")

N_OBJECTS = 8
# 48 views per object: long enough (about 0.5 s an object on one core) for a kill to land mid-stage
SETS = (f"prepare.num_train={N_OBJECTS}", "prepare.num_test=4", "generate.num_views=48")
ON_RAY = ("executor.kind=ray", "executor.actors=2")
PER_OBJECT = ("segment", "generate", "superres")


@pytest.fixture(scope="module")
def prepared(tmp_path_factory):
    """(a workspace with prepare done, a copy where segment, generate and superres ran on the local executor)."""
    base = tmp_path_factory.mktemp("ray")
    ws = base / "prepared"
    run_stages(write_workspace_params(ws, *SETS), ws, "prepare")
    reference = base / "reference"
    shutil.copytree(ws, reference)
    run_stages(write_workspace_params(reference, *SETS), reference, *PER_OBJECT)
    return ws, reference


@pytest.fixture(scope="module")
def ray_cluster():
    os.environ["RAY_USAGE_STATS_ENABLED"] = "0"
    ray.init(num_cpus=2, include_dashboard=False, logging_level="WARNING")
    yield
    ray.shutdown()


def _segmented(prepared: Path, ws: Path) -> dict:
    """A copy of ``prepared`` with segment run locally; returns the params that put the next stages on Ray."""
    shutil.copytree(prepared, ws)
    run_stages(write_workspace_params(ws, *SETS), ws, "segment")
    return write_workspace_params(ws, *SETS, *ON_RAY)


def _assert_same_artifacts(ws: Path, reference: Path, stages: tuple[str, ...]) -> None:
    for stage in stages:
        ours, theirs = ws / "artifacts" / stage, reference / "artifacts" / stage
        assert visible_files(ours) == visible_files(theirs), stage
        for rel in visible_files(ours):
            assert (ours / rel).read_bytes() == (theirs / rel).read_bytes(), f"{stage}/{rel} differs"


def _store(ws: Path) -> Path:
    return ws / "artifacts" / ".resume" / "generate" / "views"


def _markers(ws: Path) -> int:
    return len(list(_store(ws).glob("*.done.json")))


def _wait_for_markers(ws: Path, count: int, alive, timeout: float = 240) -> None:
    deadline = time.monotonic() + timeout
    while _markers(ws) < count:
        assert alive(), "the stage ended before it could be interrupted"
        assert time.monotonic() < deadline, "the stage made no progress"
        time.sleep(0.01)


def test_a_killed_driver_resumes_on_ray_after_its_finished_objects(prepared, tmp_path):
    ws, reference = tmp_path / "ws", prepared[1]
    _segmented(prepared[0], ws)
    command = [sys.executable, "-m", "pipeline", "stage", "generate", "-w", str(ws)]
    # its own session: the kill takes the driver with the Ray it started, as Ctrl-C in a terminal would
    proc = subprocess.Popen(command, env=subprocess_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            start_new_session=True)
    try:
        _wait_for_markers(ws, 2, alive=lambda: proc.poll() is None)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=60)
    finished = {m.name.removesuffix(".done.json") for m in _store(ws).glob("*.done.json")}
    assert 2 <= len(finished) < N_OBJECTS
    before = {k: v for k, v in identity(_store(ws)).items() if k in finished}
    result = subprocess.run(command, env=subprocess_env(), capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    assert f"generate views: {N_OBJECTS}/{N_OBJECTS} done" in result.stderr, "the driver reports the progress"
    assert {k: v for k, v in identity(_store(ws)).items() if k in finished} == before, "finished objects redone"
    _assert_same_artifacts(ws, reference, ("generate",))


def test_ray_gives_the_local_executors_artifacts_byte_for_byte(prepared, ray_cluster, tmp_path):
    ws, reference = tmp_path / "ws", prepared[1]
    shutil.copytree(prepared[0], ws)
    run_stages(write_workspace_params(ws, *SETS, *ON_RAY), ws, *PER_OBJECT)
    _assert_same_artifacts(ws, reference, PER_OBJECT)


def test_rejections_on_ray_are_the_local_executors(prepared, ray_cluster, tmp_path):
    """A broken photo is rejected inside a Ray actor and recorded by the driver as it is locally."""
    runs = {}
    for name, sets in (("local", ()), ("ray", ON_RAY)):
        ws = runs[name] = tmp_path / name
        shutil.copytree(prepared[0], ws)
        broken = sorted((ws / "artifacts" / "prepare" / "images").glob("test_*.png"))[0]
        broken.write_bytes(broken.read_bytes()[:100])  # a truncated PNG
        run_stages(write_workspace_params(ws, *SETS, *sets), ws, "segment")
    manifest = json.loads((runs["ray"] / "artifacts" / "segment" / "manifest.json").read_text())
    assert [r["item_id"] for r in manifest["rejected"]] == [broken.stem]
    _assert_same_artifacts(runs["ray"], runs["local"], ("segment",))


def _object_workers() -> list[int]:
    """pids of the processes running our Ray actors (Ray names them after the actor class)."""
    pids = []
    for entry in Path("/proc").iterdir():
        try:
            if entry.name.isdigit() and (entry / "cmdline").read_bytes().startswith(b"ray::_ObjectWorker"):
                pids.append(int(entry.name))
        except OSError:
            continue
    return pids


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="finds Ray's worker processes through /proc")
def test_a_killed_worker_is_restarted_and_its_object_redone(prepared, ray_cluster, tmp_path):
    ws, reference = tmp_path / "ws", prepared[1]
    params = _segmented(prepared[0], ws)
    errors = []

    def generate():
        try:
            run_stages(params, ws, "generate")
        except Exception as exc:  # noqa: BLE001 (reported by the assertion below)
            errors.append(exc)

    thread = threading.Thread(target=generate)
    thread.start()
    _wait_for_markers(ws, 1, alive=thread.is_alive)
    victims = _object_workers()
    assert victims, "no Ray worker process found"
    os.kill(victims[0], signal.SIGKILL)
    assert thread.is_alive() and _markers(ws) < N_OBJECTS, "the kill must land mid-stage"
    thread.join(timeout=300)
    assert not thread.is_alive() and not errors, errors
    _assert_same_artifacts(ws, reference, ("generate",))

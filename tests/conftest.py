import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("DVC_NO_ANALYTICS", "1")

import sys  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402

import pytest  # noqa: E402

import pipeline  # noqa: E402, F401  (its environment — OMP, DVC, malloc — for every subprocess a test starts)

# Audit hook of the smoke chain: which files each stage opened and which it renamed into place.
_AUDIT: dict | None = None


def _audit(event: str, args) -> None:
    if _AUDIT is None:
        return
    if event == "open" and isinstance(args[0], (str, bytes, Path)):
        _AUDIT["opened"].append(str(args[0]))
    elif event == "os.rename":  # os.rename and os.replace
        _AUDIT["renamed"].add(str(Path(args[1]).resolve()))


sys.addaudithook(_audit)

# CI sets MESHPOSE_REQUIRE_ALL=1: there every optional piece (the export extra, the CAD models beside the checkout)
# is present, so a skip means a test silently stopped guarding anything, and it fails instead.
_REQUIRE_ALL = os.environ.get("MESHPOSE_REQUIRE_ALL") == "1"


def _fail_skip(report) -> None:
    if _REQUIRE_ALL and report.skipped and not hasattr(report, "wasxfail"):
        reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else str(report.longrepr)
        report.outcome = "failed"
        report.longrepr = f"skipped with MESHPOSE_REQUIRE_ALL=1 ({reason})"


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    _fail_skip(outcome.get_result())


@pytest.hookimpl(hookwrapper=True)
def pytest_make_collect_report(collector):
    outcome = yield
    _fail_skip(outcome.get_result())


@dataclass
class SmokeChain:
    """The whole smoke chain, run once per session in this process: its workspace, params, and per stage the
    files it opened; ``renamed``: every file any stage moved into place by a rename."""

    root: Path
    params: dict
    opened: dict[str, list[str]]
    renamed: set[str]

    @property
    def ws(self):
        from stages.base import Workspace

        return Workspace(self.root)


@pytest.fixture(scope="session")
def smoke_chain(tmp_path_factory) -> SmokeChain:
    global _AUDIT
    from pipeline.params import resolve_params
    from stages.base import STAGE_NAMES
    from stages.registry import stage_module

    root = tmp_path_factory.mktemp("smoke_chain")
    params, opened, renamed = resolve_params("smoke"), {}, set()
    from stages.base import Workspace

    for name in STAGE_NAMES:
        _AUDIT = {"opened": [], "renamed": renamed}
        try:
            stage_module(name).run(params, Workspace(root))
        finally:
            opened[name] = _AUDIT["opened"]
            _AUDIT = None
    return SmokeChain(root, params, opened, renamed)


@pytest.fixture(scope="session")
def smoke_model_workspace(smoke_chain) -> Path:
    """A workspace with the smoke chain run (a trained category model in artifacts/merge)."""
    return smoke_chain.root

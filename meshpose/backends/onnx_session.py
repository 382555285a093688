"""Open an ONNX Runtime session and check its signature before any work (docs/CONTRACTS.md).

``open_onnx_session`` chooses ``CUDAExecutionProvider`` first when onnxruntime offers it, else the CPU, and
checks the model's input/output names (and optionally ranks) from the session metadata; a model that does not
match raises :class:`ModelSignatureError` naming the file, what is missing and what the model has.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import onnxruntime as ort

__all__ = [
    "ModelSignatureError",
    "choose_providers",
    "open_onnx_session",
    "check_signature",
    "input_spec",
    "output_spec",
]

_PREFERRED = ("CUDAExecutionProvider", "CPUExecutionProvider")


class ModelSignatureError(ValueError):
    """An ONNX model's inputs/outputs do not match what the backend needs (message names file and names)."""


def choose_providers(providers: Sequence[str] | None = None) -> list[str]:
    """Execution providers to request, best first.

    ``providers`` given: kept as asked, restricted to those onnxruntime offers (CPU always appended as fallback).
    Otherwise ``CUDAExecutionProvider`` when ``onnxruntime.get_available_providers()`` lists it, then CPU.
    """
    available = list(ort.get_available_providers())
    wanted = list(providers) if providers is not None else list(_PREFERRED)
    chosen = [p for p in wanted if p in available]
    if "CPUExecutionProvider" not in chosen:
        chosen.append("CPUExecutionProvider")
    return chosen


def _rank(shape) -> int | None:
    return None if shape is None else len(shape)


def check_signature(
    session: ort.InferenceSession,
    path: str | Path,
    required_inputs: Iterable[str] | Mapping[str, int | None] = (),
    required_outputs: Iterable[str] | Mapping[str, int | None] = (),
) -> None:
    """Raise :class:`ModelSignatureError` when a required name is absent (or has another rank).

    ``required_inputs`` / ``required_outputs``: names, or a mapping name → rank (``None`` = any rank).
    """
    problems = []
    for kind, required, metas in (
        ("input", required_inputs, session.get_inputs()),
        ("output", required_outputs, session.get_outputs()),
    ):
        have = {m.name: m.shape for m in metas}
        req = dict(required) if isinstance(required, Mapping) else {name: None for name in required}
        missing = [n for n in req if n not in have]
        if missing:
            problems.append(f"missing {kind}(s) {missing}")
        for name, rank in req.items():
            if name in have and rank is not None and _rank(have[name]) != rank:
                problems.append(f"{kind} '{name}' has rank {_rank(have[name])} (shape {have[name]}), expected {rank}")
    if problems:
        sig_in = {m.name: m.shape for m in session.get_inputs()}
        sig_out = {m.name: m.shape for m in session.get_outputs()}
        raise ModelSignatureError(
            f"{path}: " + "; ".join(problems) + f". The model has inputs {sig_in} and outputs {sig_out}."
        )


def open_onnx_session(
    path: str | Path,
    required_inputs: Iterable[str] | Mapping[str, int | None] = (),
    required_outputs: Iterable[str] | Mapping[str, int | None] = (),
    providers: Sequence[str] | None = None,
    intra_op_num_threads: int | None = None,
) -> ort.InferenceSession:
    """Open ``path`` on the best provider and check its signature before returning it.

    Raises ``FileNotFoundError`` (naming the file) when it does not exist and :class:`ModelSignatureError` when a
    required input/output is missing or has the wrong rank.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"ONNX model not found: {path}")
    options = ort.SessionOptions()
    if intra_op_num_threads is not None:
        options.intra_op_num_threads = int(intra_op_num_threads)
    options.log_severity_level = 3
    session = ort.InferenceSession(str(path), sess_options=options, providers=choose_providers(providers))
    check_signature(session, path, required_inputs, required_outputs)
    return session


def input_spec(session: ort.InferenceSession, name: str):
    """The ``NodeArg`` (name, shape, type string such as ``'tensor(float)'``) of input ``name``."""
    for m in session.get_inputs():
        if m.name == name:
            return m
    raise KeyError(name)


def output_spec(session: ort.InferenceSession, name: str):
    """The ``NodeArg`` of output ``name``."""
    for m in session.get_outputs():
        if m.name == name:
            return m
    raise KeyError(name)

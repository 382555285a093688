"""Write a torch module to one ONNX file: torch's dynamo exporter when onnxscript is installed, else (or when
dynamo cannot export the module) the TorchScript exporter; the caller is told which one wrote the file.

The dynamo exporter (``torch.onnx.export(..., dynamo=True)``) is torch's supported path and needs onnxscript
(the ``export`` extra); it writes opset 18 or later. The TorchScript exporter is the fallback torch still ships.
Both write the same input and output names and dynamic axes, so the backends' signature checks
(``meshpose.backends.onnx_session``) read either.
"""

from __future__ import annotations

import importlib.util
import logging
import warnings
from pathlib import Path

__all__ = ["DYNAMO_MIN_OPSET", "export_onnx", "written_opset"]

DYNAMO_MIN_OPSET = 18
_log = logging.getLogger(__name__)


def written_opset(opset: int, exporter: str) -> int:
    """The opset :func:`export_onnx` wrote when asked for ``opset`` and it reports ``exporter``."""
    return max(opset, DYNAMO_MIN_OPSET) if exporter == "dynamo" else opset


def export_onnx(module, args: tuple, path: str | Path, inputs: list[str], outputs: list[str],
                dynamic_axes: dict[str, dict[int, str]], opset: int = DYNAMO_MIN_OPSET,
                prefer: str = "dynamo", external_data: bool = False) -> str:
    """Export ``module`` (eval mode, no grad) called on ``args`` to ``path``.

    Args:
        inputs, outputs: the graph's input and output names, in the order of ``args`` and of the outputs.
        dynamic_axes: per name, the axes whose size is free and their symbolic names, e.g.
            ``{"images": {0: "batch"}}``.
        opset: the ONNX opset (raised to :data:`DYNAMO_MIN_OPSET` for the dynamo exporter).
        prefer: 'dynamo' (falls back to TorchScript when onnxscript is missing or the export fails) or
            'torchscript'.
        external_data: the dynamo exporter writes the weights to ``<path>.data`` beside the graph (needed above
            protobuf's 2 GB; onnxruntime reads it from the same folder). TorchScript does so by itself above 2 GB.
    Returns:
        the exporter that wrote the file: 'dynamo' or 'torchscript (reason)'.
    """
    import torch

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    module = module.eval()
    reason = "asked for"
    if prefer == "dynamo":
        if importlib.util.find_spec("onnxscript") is None:
            reason = "onnxscript not installed"
        else:
            registry_log = logging.getLogger("torch.onnx._internal.exporter._registration")
            level = registry_log.level
            try:
                # it logs each torchvision op it skips; torchvision is not installed beside this torch by design
                registry_log.setLevel(logging.ERROR)
                with warnings.catch_warnings(), torch.no_grad():
                    warnings.simplefilter("ignore")
                    torch.onnx.export(module, args, str(path), input_names=inputs, output_names=outputs,
                                      dynamic_axes=dynamic_axes, opset_version=written_opset(opset, "dynamo"),
                                      dynamo=True, external_data=external_data, verbose=False)
                return "dynamo"
            except Exception as exc:  # any failure of the new exporter: fall back, and say why
                reason = f"dynamo failed: {type(exc).__name__}: {str(exc).splitlines()[0][:200]}"
                _log.warning("%s: %s; exporting with TorchScript", path.name, reason)
            finally:
                registry_log.setLevel(level)
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")
        torch.onnx.export(module, args, str(path), input_names=inputs, output_names=outputs,
                          dynamic_axes=dynamic_axes, opset_version=opset, do_constant_folding=True, dynamo=False)
    return f"torchscript ({reason})"

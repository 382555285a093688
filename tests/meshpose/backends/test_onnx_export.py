"""export_onnx: dynamo when onnxscript is there, TorchScript as the named fallback; the same graph either way."""

from __future__ import annotations

import importlib.util

import numpy as np
import onnxruntime as ort
import pytest
import torch

from meshpose.backends import onnx_export
from meshpose.backends.onnx_export import export_onnx


class _Net(torch.nn.Module):
    def __init__(self):
        super().__init__()
        torch.manual_seed(0)
        self.conv = torch.nn.Conv2d(3, 4, 3, padding=1)

    def forward(self, images):
        return torch.nn.functional.normalize(self.conv(images), dim=1)


def _run(path, x):
    return ort.InferenceSession(str(path)).run(["y"], {"x": x})[0]


@pytest.mark.parametrize("prefer", ["dynamo", "torchscript"])
def test_both_exporters_give_the_modules_outputs_at_any_batch(tmp_path, prefer):
    if prefer == "dynamo":
        pytest.importorskip("onnxscript")
    net = _Net().eval()
    used = export_onnx(net, (torch.rand(2, 3, 8, 8),), tmp_path / "m.onnx", ["x"], ["y"],
                       {"x": {0: "batch"}, "y": {0: "batch"}}, prefer=prefer)
    assert used.startswith(prefer)
    for n in (1, 5):
        x = np.random.default_rng(n).random((n, 3, 8, 8), dtype=np.float32)
        with torch.no_grad():
            np.testing.assert_allclose(_run(tmp_path / "m.onnx", x), net(torch.from_numpy(x)).numpy(), atol=1e-5)


def test_without_onnxscript_it_says_it_fell_back(tmp_path, monkeypatch):
    real = importlib.util.find_spec
    monkeypatch.setattr(onnx_export.importlib.util, "find_spec",
                        lambda name, *a: None if name == "onnxscript" else real(name, *a))
    used = export_onnx(_Net(), (torch.rand(1, 3, 8, 8),), tmp_path / "m.onnx", ["x"], ["y"], {"x": {0: "b"}})
    assert used == "torchscript (onnxscript not installed)"
    assert (tmp_path / "m.onnx").is_file()

"""Loading is safe: pickled payloads never run, ONNX models are checked before any work, table paths stay in
the workspace, params YAML is read with safe_load (issue: "Loading is safe")."""

from __future__ import annotations

import ast
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from reliability_helpers import REPO, run_stages, smoke_params, write_workspace_params

from schemas.parquet import ArtifactError


class _Payload:
    """Unpickling this calls ``os.mkdir(marker)``: the marker folder appearing means code ran on load."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return os.mkdir, (self.marker,)


@pytest.fixture
def poisoned_checkpoint(tmp_path):
    import torch

    marker = tmp_path / "payload_ran"
    path = tmp_path / "encoder.pt"
    torch.save({"state_dict": {}, "settings_json": "{}", "extra": _Payload(marker)}, path)
    # the payload is live: an unsafe load would run it
    torch.load(path, map_location="cpu", weights_only=False)
    assert marker.is_dir()
    marker.rmdir()
    return path, marker


def test_encoder_checkpoint_with_a_pickled_callable_is_refused(poisoned_checkpoint):
    from meshpose.inference.model import load_encoder

    path, marker = poisoned_checkpoint
    with pytest.raises(ArtifactError, match="not a valid encoder checkpoint"):
        load_encoder(path)
    assert not marker.exists(), "the pickled payload ran"


def test_user_backbone_weights_with_a_pickled_callable_are_refused(poisoned_checkpoint):
    """A user's ImageNet `.pth` (build_encoder(weights=...)) goes through the same safe loader."""
    from meshpose.model.encoder import build_encoder

    path, marker = poisoned_checkpoint
    with pytest.raises(ValueError, match="cannot be read as torch weights"):
        build_encoder("resnet_tiny", d=8, weights=path)
    assert not marker.exists(), "the pickled payload ran"


def test_npz_with_a_pickled_object_array_is_refused(tmp_path):
    from schemas.npz import read_npz
    from schemas.segment import CROP_NPZ

    marker = tmp_path / "payload_ran"
    path = tmp_path / "crop.npz"
    payload = np.empty(1, dtype=object)
    payload[0] = _Payload(marker)
    np.savez(path, image=payload, mask=payload)
    with pytest.raises(ArtifactError, match="not a readable NPZ"):
        read_npz(path, CROP_NPZ)
    assert not marker.exists()


# ----------------------------------------------------------------------------------------------------- ONNX
def _onnx(path: Path, inputs: dict[str, int], outputs: dict[str, int]) -> Path:
    """A tiny graph with the given input/output names and ranks (each output copies the first input of its
    rank, or is a constant)."""
    import onnx
    from onnx import TensorProto, helper

    def info(name, rank):
        return helper.make_tensor_value_info(name, TensorProto.FLOAT, [f"{name}_{i}" for i in range(rank)])

    nodes = []
    for name, rank in outputs.items():
        source = next((i for i, r in inputs.items() if r == rank), None)
        if source is not None:
            nodes.append(helper.make_node("Identity", [source], [name]))
        else:
            value = helper.make_tensor(f"{name}_value", TensorProto.FLOAT, [1] * rank, [0.0])
            nodes.append(helper.make_node("Constant", [], [name], value=value))
    graph = helper.make_graph(nodes, "g", [info(n, r) for n, r in inputs.items()],
                              [info(n, r) for n, r in outputs.items()])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.save(model, str(path))
    return path


@pytest.fixture(scope="module")
def prepared(tmp_path_factory):
    root = tmp_path_factory.mktemp("loading") / "ws"
    params = write_workspace_params(root)
    run_stages(params, root, "prepare", "segment", "generate")
    return root


def _copy(prepared, tmp_path) -> Path:
    ws = tmp_path / "ws"
    shutil.copytree(prepared, ws)
    return ws


SAM_DECODER_INPUTS = {"image_embeddings": 4, "point_coords": 3, "point_labels": 2, "mask_input": 4,
                      "has_mask_input": 1, "orig_im_size": 1}
SAM_DECODER_OUTPUTS = {"masks": 4, "iou_predictions": 2, "low_res_masks": 4}


@pytest.mark.parametrize(("which", "named"), [("encoder", "input_image"), ("decoder", "iou_predictions")])
def test_sam_onnx_with_the_wrong_signature_fails_before_any_work(prepared, tmp_path, which, named):
    from meshpose.backends.onnx_session import ModelSignatureError

    ws = _copy(prepared, tmp_path)
    shutil.rmtree(ws / "artifacts" / "segment")
    if which == "encoder":  # 'image' instead of 'input_image'
        encoder = _onnx(tmp_path / "enc.onnx", {"image": 4}, {"image_embeddings": 4})
        decoder = _onnx(tmp_path / "dec.onnx", SAM_DECODER_INPUTS, SAM_DECODER_OUTPUTS)
    else:  # no iou_predictions output
        encoder = _onnx(tmp_path / "enc.onnx", {"input_image": 4}, {"image_embeddings": 4})
        decoder = _onnx(tmp_path / "dec.onnx", SAM_DECODER_INPUTS,
                        {k: v for k, v in SAM_DECODER_OUTPUTS.items() if k != "iou_predictions"})
    params = smoke_params("segment.backend=sam_onnx", f"segment.encoder_path={encoder}",
                          f"segment.decoder_path={decoder}")
    with pytest.raises(ModelSignatureError) as info:
        run_stages(params, ws, "segment")
    message = str(info.value)
    assert named in message and str(encoder if which == "encoder" else decoder) in message
    if which == "encoder":
        assert "'image'" in message, "the message should say what the model has"
    assert not (ws / "artifacts" / "segment").exists(), "segment did work before checking its model"


def test_superres_onnx_with_the_wrong_inputs_fails_before_any_work(prepared, tmp_path):
    ws = _copy(prepared, tmp_path)
    model = _onnx(tmp_path / "esrgan.onnx", {"x": 4, "y": 4}, {"z": 4})
    params = smoke_params("superres.backend=esrgan_onnx", f"superres.model_path={model}", "superres.scale=2")
    with pytest.raises(ValueError) as info:
        run_stages(params, ws, "superres")
    assert "expected 1 input" in str(info.value) and "'x'" in str(info.value) and "'y'" in str(info.value)
    assert not (ws / "artifacts" / "superres").exists()


# ------------------------------------------------------------------------------------------ table paths
@pytest.mark.parametrize("bad", ["../outside.png", "/etc/passwd", "artifacts/../../outside.png", "~/x.png"])
def test_a_table_path_escaping_the_workspace_is_refused_on_read(prepared, tmp_path, bad):
    import pyarrow as pa
    import pyarrow.parquet as pq

    ws = _copy(prepared, tmp_path)
    shutil.rmtree(ws / "artifacts" / "segment")
    table_path = ws / "artifacts" / "prepare" / "images.parquet"
    table = pq.read_table(table_path)
    paths = table.column("path").to_pylist()
    paths[0] = bad
    pq.write_table(table.set_column(table.column_names.index("path"), "path", pa.array(paths)), table_path)
    with pytest.raises(ArtifactError, match="must be relative to the workspace and stay inside it"):
        run_stages(smoke_params(), ws, "segment")
    assert not (ws / "artifacts" / "segment").exists()


def test_workspace_resolve_refuses_escapes_including_symlinks(tmp_path):
    from stages.base import Workspace

    root = tmp_path / "ws"
    (root / "artifacts").mkdir(parents=True)
    (tmp_path / "ws2").mkdir()
    (tmp_path / "outside.png").write_bytes(b"x")
    (root / "artifacts" / "link.png").symlink_to(tmp_path / "outside.png")
    ws = Workspace(root)
    assert ws.resolve("artifacts/prepare/images/a.png") == (root / "artifacts/prepare/images/a.png").resolve()
    for bad in ("../outside.png", "/etc/passwd", "artifacts/../../outside.png", "../ws2/x",
                "artifacts/link.png"):
        with pytest.raises(ValueError, match="escapes the workspace"):
            ws.resolve(bad)


# ---------------------------------------------------------------------------------------------- YAML
def test_params_yaml_with_a_python_tag_is_refused_without_running_it(tmp_path):
    from typer.testing import CliRunner

    from pipeline.cli import app
    from pipeline.params import load_params
    from stages.base import ConfigError

    marker = tmp_path / "payload_ran"
    ws = tmp_path / "ws"
    ws.mkdir()
    (ws / "params.yaml").write_text(f"base:\n  seed: !!python/object/apply:os.mkdir ['{marker}']\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_params(ws / "params.yaml")
    result = CliRunner().invoke(app, ["stage", "prepare", "-w", str(ws)])
    assert result.exit_code == 2 and "not valid YAML" in result.output
    assert not marker.exists() and not (ws / "artifacts").exists()


def test_a_set_value_with_a_python_tag_stays_a_string(tmp_path):
    from pipeline.params import parse_set, resolve_params
    from stages.base import ConfigError

    marker = tmp_path / "payload_ran"
    tag = f"!!python/object/apply:os.mkdir ['{marker}']"
    assert parse_set(f"base.category={tag}") == (["base", "category"], tag)
    with pytest.raises(ConfigError, match="base.seed"):
        resolve_params("smoke", [f"base.seed={tag}"])
    assert not marker.exists()


# ------------------------------------------------------------------------------------- the code itself
SOURCE_DIRS = ("schemas", "meshpose", "stages", "pipeline", "benchmarks")
FORBIDDEN_CALLS = {("pickle", "load"), ("pickle", "loads"), ("pickle", "Unpickler"), ("dill", "load"),
                   ("dill", "loads"), ("joblib", "load"), ("pd", "read_pickle"), ("pandas", "read_pickle"),
                   ("yaml", "load"), ("yaml", "load_all"), ("yaml", "full_load"), ("yaml", "unsafe_load"),
                   ("yaml", "unsafe_load_all"), ("marshal", "loads"), ("torch", "jit")}


def _keyword(call: ast.Call, name: str):
    for kw in call.keywords:
        if kw.arg == name:
            return kw.value.value if isinstance(kw.value, ast.Constant) else "<not a constant>"
    return None


def test_the_code_loads_nothing_unsafely():
    """Every torch.load says weights_only=True, every np.load allow_pickle=False; no pickle/unsafe YAML loader."""
    problems = []
    for folder in SOURCE_DIRS:
        for path in sorted((REPO / folder).rglob("*.py")):
            tree = ast.parse(path.read_text(), str(path))
            for node in ast.walk(tree):
                where = f"{path.relative_to(REPO)}:{getattr(node, 'lineno', '?')}"
                if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and \
                        isinstance(node.func.value, ast.Name):
                    owner, attr = node.func.value.id, node.func.attr
                    if owner == "torch" and attr == "load" and _keyword(node, "weights_only") is not True:
                        problems.append(f"{where}: torch.load without weights_only=True")
                    if owner in ("np", "numpy") and attr == "load" and _keyword(node, "allow_pickle") is not False:
                        problems.append(f"{where}: np.load without allow_pickle=False")
                    if (owner, attr) in FORBIDDEN_CALLS:
                        problems.append(f"{where}: {owner}.{attr}")
                if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and \
                        node.value.id == "yaml" and node.attr in ("Loader", "UnsafeLoader", "FullLoader"):
                    problems.append(f"{where}: yaml.{node.attr}")
                if isinstance(node, (ast.Import, ast.ImportFrom)):
                    names = [a.name for a in node.names] + ([node.module] if isinstance(node, ast.ImportFrom)
                                                           and node.module else [])
                    if any(n in ("pickle", "cPickle", "dill", "shelve") for n in names):
                        problems.append(f"{where}: imports {names}")
    assert problems == []

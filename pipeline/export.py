"""Export models to the formats other runtimes run.

`pipeline export estimator --from artifacts/merge --to DIR`: a trained model → a folder that
`PoseEstimator.load(DIR)` runs with onnxruntime and numpy alone (schemas/estimator.py).
`pipeline export zero123 --from DIFFUSERS_DIR --to ONNX_DIR`: a diffusers Zero-1-to-3 checkpoint → the ONNX
folder contract the `zero123_onnx` generate backend runs (needs the `export` extra: diffusers, transformers)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

app = typer.Typer(no_args_is_help=True, add_completion=False, help=__doc__)


@app.callback()
def _group() -> None:
    """Export models to the formats the backends run."""


@app.command("estimator")
def estimator(
    source: Annotated[Path, typer.Option("--from", help="a trained model folder (artifacts/merge, "
                                                        "artifacts/upper_bound, …) or a workspace root")],
    target: Annotated[Path, typer.Option("--to", help="folder to write: encoder.onnx, category_mesh.npz, "
                                                      "pose_grid.npz, estimator.json (and category_hull.npz "
                                                      "when the model has hulls)")],
    opset: Annotated[int, typer.Option(help="ONNX opset of encoder.onnx (the dynamo exporter writes 18 or "
                                            "later)")] = 18,
) -> None:
    """Export a trained estimator: the encoder as ONNX (dynamic batch), the category mesh, the pose grid of
    the search its workspace's evaluate section sets (the defaults outside a workspace) and a manifest. Load
    it with `PoseEstimator.load(DIR)` or `pipeline predict --model DIR`; torch is not needed to run it."""
    from meshpose.inference.exported import export_estimator
    from meshpose.inference.predictor import resolve_model_dir
    from pipeline.predict import search_settings_of
    from schemas.io import ArtifactError

    try:
        folder = resolve_model_dir(source)
        manifest = export_estimator(folder, target, search_settings_of(folder), opset=opset)
    except ArtifactError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    size = sum(p.stat().st_size for p in manifest.parent.iterdir() if p.is_file())
    exporter = json.loads(manifest.read_text())["exporter"]
    typer.echo(f"wrote {manifest.parent} ({size / 2**20:.1f} MiB; encoder.onnx by the {exporter} exporter)")


@app.command("zero123")
def zero123(
    source: Annotated[Path, typer.Option("--from", help="diffusers folder (kxic/zero123-xl layout: unet, vae, "
                                                        "image_encoder, cc_projection or clip_camera_projection)")],
    target: Annotated[Path, typer.Option("--to", help="ONNX folder to write")],
    opset: Annotated[int, typer.Option(help="ONNX opset (the dynamo exporter writes 18 or later)")] = 18,
) -> None:
    """Export every model of a Zero-1-to-3 checkpoint to ONNX, plus the scheduler config."""
    from meshpose.backends.zero123_export import export_zero123

    try:
        out = export_zero123(source, target, opset=opset)
    except ModuleNotFoundError as exc:  # diffusers / transformers are the `export` extra, imported lazily
        raise RuntimeError(f"the exporter needs the `export` extra (pip install -e '.[export]'): {exc}") from None
    exporters = json.loads((out / "export.json").read_text())["exporters"]
    typer.echo(f"wrote {out} ({', '.join(f'{k}: {v}' for k, v in exporters.items())})")

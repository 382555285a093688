"""``pipeline predict IMAGES... --model DIR [--out DIR]``: the pose of new images with a trained model.

Per image: ``<stem>_pose.json`` (the top-k hypotheses, the box and crop) and ``<stem>_pose.png`` (the best
hypothesis drawn on the image: axes and the category's mean box); for all images one ``predictions.parquet``
(:class:`PredictRow`). Images that cannot be read or in which no object is found are reported and skipped;
the exit code is 0 when at least one image succeeded, 1 otherwise (2 for a bad model or option).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, ClassVar, Literal

import typer
from pydantic import BaseModel, Field
from rich.markup import escape

from schemas.common import Rotation9

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp"}

app = typer.Typer(add_completion=False, rich_markup_mode=None)


class PredictRow(BaseModel):
    """<out>/predictions.parquet: top-k hypotheses per image, rank 0 = best. Angles in degrees."""

    SCHEMA_VERSION: ClassVar[int] = 1
    image: str = Field(description="the image path as given on the command line")
    rank: int = Field(ge=0)
    rotation: Rotation9 = Field(description="frame → camera rotation: the learned category frame, or the "
                                            "object frame when an alignment was given")
    azimuth_deg: float
    elevation_deg: float
    theta_deg: float
    score: float = Field(description="mean vertex-feature agreement, higher is better")


def parse_box(text: str | None) -> tuple[float, float, float, float] | None:
    """'x0,y0,x1,y1' (pixels) → a 4-tuple of floats; None stays None."""
    if text is None:
        return None
    try:
        values = tuple(float(v) for v in text.replace(" ", "").split(","))
    except ValueError:
        values = ()
    if len(values) != 4 or not (values[2] > values[0] and values[3] > values[1]):
        raise typer.BadParameter(f"expected x0,y0,x1,y1 with x1 > x0 and y1 > y0, got {text!r}", param_hint="--box")
    return values  # type: ignore[return-value]


def read_alignment(path: Path | None):
    """A 3×3 rotation from a .npy file or a JSON file (9 numbers, a 3×3 list, or {"alignment": ...})."""
    if path is None:
        return None
    import numpy as np

    from meshpose.inference.locate import check_rotation

    try:
        if path.suffix == ".npy":
            values = np.load(path, allow_pickle=False)
        else:
            values = json.loads(path.read_text())
            if isinstance(values, dict):
                values = values.get("alignment", values.get("rotation"))
        return check_rotation(np.asarray(values, dtype=float))
    except (OSError, ValueError, TypeError) as exc:
        raise typer.BadParameter(f"{path}: {exc}", param_hint="--alignment") from None


def expand_images(paths: list[Path]) -> list[Path]:
    """Files as given; folders → their image files (sorted, not recursive)."""
    out: list[Path] = []
    for p in paths:
        if p.is_dir():
            out += sorted(q for q in p.iterdir() if q.is_file() and q.suffix.lower() in IMAGE_SUFFIXES)
        else:
            out.append(p)
    return out


def _unique_stem(stem: str, used: dict[str, int]) -> str:
    n = used.get(stem, 0)
    used[stem] = n + 1
    return stem if n == 0 else f"{stem}_{n}"


def hypothesis_dict(rank: int, h) -> dict:
    import numpy as np

    return {"rank": rank, "score": float(h.score), "rotation": np.asarray(h.rotation, float).tolist(),
            "azimuth_deg": float(np.degrees(h.azimuth)), "elevation_deg": float(np.degrees(h.elevation)),
            "theta_deg": float(np.degrees(h.theta))}


@app.command(help="Estimate the pose of the object in each image with a trained model: per image a JSON and an "
                  "overlay PNG (<stem>_pose.json / <stem>_pose.png), and one predictions.parquet for all. "
                  "Poses are in the learned category frame unless --alignment maps them to an object frame.")
def predict(
    images: Annotated[list[Path], typer.Argument(metavar="IMAGE", help="image files, or folders of them")],
    model: Annotated[Path, typer.Option("--model", "-m", metavar="DIR",
                                        help="the trained model: a workspace's artifacts/merge (or the workspace "
                                             "root)")] = Path("artifacts/merge"),
    out: Annotated[Path, typer.Option("--out", "-o", metavar="DIR", file_okay=False,
                                      help="where the JSON, PNG and Parquet files go")] = Path("artifacts/predict"),
    top_k: Annotated[int, typer.Option("--top-k", min=1, help="hypotheses kept per image (at most; distinct "
                                                             "poses)")] = 3,
    box: Annotated[str | None, typer.Option("--box", metavar="x0,y0,x1,y1",
                                            help="object box in pixels, for every image (default: segment: "
                                                 "threshold on a white background, else GrabCut); with a box "
                                                 "there is no mask, and the search's silhouette term is off")] = None,
    alignment: Annotated[Path | None, typer.Option(
        "--alignment", metavar="FILE", dir_okay=False,
        help="3×3 rotation A (.npy, or JSON: 9 numbers or 3×3) mapping the learned frame to an object frame "
             "(R_object = R·A; from one annotated image, A = R_predᵀ·R_true)")] = None,
    mode: Annotated[str, typer.Option(help="'fast' (grid + refinement) or 'reference' (NeMo-style, slow)")]
    = "fast",
    device: Annotated[str, typer.Option(help="'cpu', 'cuda' or 'auto'")] = "cpu",
    crop_fit: Annotated[str | None, typer.Option(
        "--crop-fit", metavar="F[,F...]",
        help="the box's long side as a fraction of the crop; several: try each (default: 0.50…0.90 in fast "
             "mode, 0.78 in reference mode); in fast mode the crop's centre is searched too "
             "(evaluate.box_centre_shifts_px of the model's run) and the crop kept as its "
             "evaluate.box_crop_choice says: the best-scoring crop of the pose most crops found (consensus), or "
             "the best-scoring crop (best)")] = None,
) -> None:
    from pipeline.cli import guarded

    guarded(_predict)(images, model, out, top_k, parse_box(box), read_alignment(alignment), mode, device,
                      parse_fits(crop_fit))


def parse_fits(text: str | None) -> tuple[float, ...] | None:
    """``--crop-fit`` "0.7" or "0.6,0.7,0.8" → floats; None stays None (the estimator's default)."""
    if text is None:
        return None
    from stages.base import ConfigError

    try:
        fits = tuple(float(part) for part in text.split(",") if part.strip())
    except ValueError:
        raise ConfigError(f"--crop-fit {text!r}: expected numbers, e.g. 0.78 or 0.6,0.7,0.8") from None
    if not fits or not all(0.05 <= f <= 1.5 for f in fits):
        raise ConfigError(f"--crop-fit {text!r}: every fit must be in [0.05, 1.5]")
    return fits


def _predict(images: list[Path], model: Path, out: Path, top_k: int, box, alignment, mode: str, device: str,
             crop_fit: tuple[float, ...] | None = None) -> None:
    import cv2
    import numpy as np

    from meshpose.imageio import ImageReadError
    from meshpose.inference.locate import ObjectNotFoundError
    from meshpose.inference.predictor import PoseEstimator, resolve_model_dir
    from pipeline.cli import console, err
    from schemas.io import atomic_write_text
    from schemas.parquet import write_rows
    from stages.base import ConfigError

    if mode not in ("fast", "reference"):
        raise ConfigError(f"--mode must be 'fast' or 'reference', got {mode!r}")
    paths = expand_images(images)
    if not paths:
        raise ConfigError("no images given (folders hold no .png/.jpg/... files)")
    folder = resolve_model_dir(model)
    estimator = PoseEstimator.load(folder, search_settings_of(folder), mode=_mode(mode), alignment=alignment,
                                   device=device, crop_fit=crop_fit)
    out.mkdir(parents=True, exist_ok=True)
    frame = "object frame (aligned)" if alignment is not None else "learned category frame"
    rows: list[PredictRow] = []
    used: dict[str, int] = {}
    failed = 0
    for path in paths:
        try:
            pred = estimator.estimate(path, box=box, top_k=top_k)
        except (ImageReadError, ObjectNotFoundError) as exc:
            failed += 1
            why = exc.reason if isinstance(exc, ImageReadError) else str(exc)
            err.print(f"[yellow]skipped {escape(str(path))}: {escape(why)}[/yellow]")
            continue
        stem = _unique_stem(path.stem, used)
        hyps = [hypothesis_dict(rank, h) for rank, h in enumerate(pred.hypotheses)]
        png = out / f"{stem}_pose.png"
        if pred.hypotheses:
            picture = estimator.overlay(pred.image, pred.hypotheses[0], pred.crop)
            if not cv2.imwrite(str(png), cv2.cvtColor(picture, cv2.COLOR_RGB2BGR)):
                raise RuntimeError(f"could not write {png}")
        record = {"image": str(path), "image_size": [int(pred.image.shape[1]), int(pred.image.shape[0])],
                  "model": str(estimator.model_dir), "category": estimator.category, "frame": frame,
                  "box_half_extents": list(estimator.extent), "crop": pred.crop.to_dict(), "hypotheses": hyps,
                  "overlay": png.name if pred.hypotheses else None}
        atomic_write_text(out / f"{stem}_pose.json", json.dumps(record, indent=2))
        rows += [PredictRow(image=str(path), rank=h["rank"], rotation=np.ravel(h["rotation"]).tolist(),
                            azimuth_deg=h["azimuth_deg"], elevation_deg=h["elevation_deg"],
                            theta_deg=h["theta_deg"], score=h["score"]) for h in hyps]
        if hyps:
            b = hyps[0]
            console.print(f"{escape(str(path))}: az {b['azimuth_deg']:.0f}° el {b['elevation_deg']:.0f}° "
                          f"θ {b['theta_deg']:.0f}° score {b['score']:.3f} (box {pred.crop.located_by}) → "
                          f"{escape(str(png))}")
    done = len(paths) - failed
    if done:
        write_rows(out / "predictions.parquet", rows, PredictRow)
        console.print(f"{done} of {len(paths)} image(s) done; poses in the {frame}; "
                      f"table {escape(str(out / 'predictions.parquet'))}")
    else:
        err.print(f"[red]no image could be processed ({failed} skipped)[/red]")
        raise typer.Exit(1)


def _run_evaluate_section(model_dir: Path) -> dict:
    """The ``evaluate`` section of the workspace's params.yaml when the model folder sits in a workspace
    (``<ws>/artifacts/<stage>``); else empty."""
    from pipeline.params import PARAMS_FILE, load_params

    params_file = Path(model_dir).resolve().parent.parent / PARAMS_FILE
    return (load_params(params_file).get("evaluate") or {}) if params_file.is_file() else {}


def search_settings_of(model_dir: Path):
    """The pose search a model's own run used: an exported estimator's recorded settings; the ``evaluate``
    section of the workspace's params.yaml when the model folder sits in a workspace; else the defaults."""
    from meshpose.inference.exported import exported_search_settings
    from meshpose.inference.predictor import SearchSettings

    exported = exported_search_settings(model_dir)
    if exported is not None:
        return SearchSettings.model_validate(exported)
    return SearchSettings.from_section(_run_evaluate_section(model_dir))


def alignment_kind_of(model_dir: Path) -> str:
    """The one-image alignment a model's run evaluated with: the workspace's ``evaluate.alignment`` when the model
    folder sits in a workspace; else the default (``meshpose.metrics.DEFAULT_ALIGNMENT_KIND``)."""
    from meshpose.metrics import DEFAULT_ALIGNMENT_KIND

    return str(_run_evaluate_section(model_dir).get("alignment", DEFAULT_ALIGNMENT_KIND))


def _mode(mode: str) -> Literal["fast", "reference"]:
    return "reference" if mode == "reference" else "fast"


if __name__ == "__main__":  # pragma: no cover
    app()

"""``pipeline align PHOTO --azimuth A --elevation E --theta T --model DIR --out A.json``: the alignment of a
zero-annotation model's learned frame to your object frame, from one photo you annotated.

Predicts the photo, composes A = R_predᵀ·R_true from the angles given (the zero-annotation protocol's
``alignment_from_one``; with ``--kind yaw`` only its turn about up, so the photo's own elevation and roll errors
do not tilt every later prediction) and writes the JSON that ``pipeline predict --alignment`` reads, plus
``<out stem>.png``: the photo's aligned prediction drawn on it (your pose by construction, or with ``yaw`` your
azimuth at the model's elevation and roll), so you can check that the angles mean what you meant. Angles are
PASCAL3D+'s, in degrees.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

app = typer.Typer(add_completion=False, rich_markup_mode=None)


@app.command(help=__doc__)
def align(
    photo: Annotated[Path, typer.Argument(metavar="PHOTO", dir_okay=False, help="the annotated photo")],
    azimuth: Annotated[float, typer.Option(help="the object's azimuth in the photo, degrees (PASCAL3D+)")],
    elevation: Annotated[float, typer.Option(help="its elevation, degrees")],
    theta: Annotated[float, typer.Option(help="its in-plane rotation, degrees")] = 0.0,
    model: Annotated[Path, typer.Option("--model", "-m", metavar="DIR", help="the trained model (a workspace's "
                                        "artifacts/merge, the workspace root, or an exported estimator)")]
    = Path("artifacts/merge"),
    out: Annotated[Path, typer.Option("--out", "-o", metavar="FILE", dir_okay=False,
                                      help="the alignment JSON to write")] = Path("alignment.json"),
    box: Annotated[str | None, typer.Option("--box", metavar="x0,y0,x1,y1",
                                            help="the object's box in pixels (default: segment)")] = None,
    kind: Annotated[str | None, typer.Option(
        "--kind", metavar="rotation|yaw", help="what the photo fixes of the learned frame: 'rotation' (all of it, "
                                               "the paper) or 'yaw' (its turn about up only); default: the model's "
                                               "run's evaluate.alignment")] = None,
) -> None:
    from pipeline.cli import guarded

    guarded(_align)(photo, azimuth, elevation, theta, model, out, box, kind)


def _align(photo: Path, azimuth: float, elevation: float, theta: float, model: Path, out: Path, box_text,
           kind: str | None) -> None:
    import cv2
    import numpy as np
    from rich.markup import escape

    from meshpose.inference.predictor import PoseEstimator, resolve_model_dir
    from meshpose.metrics import ALIGNMENT_KINDS
    from pipeline.cli import console
    from pipeline.predict import alignment_kind_of, parse_box, search_settings_of
    from schemas.io import atomic_write_text

    folder = resolve_model_dir(model)
    kind = alignment_kind_of(folder) if kind is None else kind
    if kind not in ALIGNMENT_KINDS:
        raise typer.BadParameter(f"--kind must be one of {', '.join(ALIGNMENT_KINDS)}, got {kind!r}")
    estimator = PoseEstimator.load(folder, search_settings_of(folder))
    result = estimator.align(photo, azimuth, elevation, theta, box=parse_box(box_text), kind=kind)
    best = result.prediction.hypotheses[0]
    record = {"alignment": np.asarray(result.A, float).tolist(),
              "from": {"image": str(photo), "azimuth_deg": azimuth, "elevation_deg": elevation, "theta_deg": theta,
                       "box": list(result.prediction.crop.box), "learned_rotation": best.rotation.tolist(),
                       "score": float(best.score), "kind": kind},
              "model": str(folder), "category": estimator.category,
              "convention": "R_object = R_learned · alignment (rotations map a frame to the camera)"}
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out, json.dumps(record, indent=2) + "\n")
    png = out.with_suffix(".png")
    label = f"aligned: az {azimuth:.0f} el {elevation:.0f} th {theta:.0f} score {best.score:.3f}"
    picture = estimator.overlay(result.prediction.image, result.aligned, result.prediction.crop, label=label)
    if not cv2.imwrite(str(png), cv2.cvtColor(picture, cv2.COLOR_RGB2BGR)):
        raise RuntimeError(f"could not write {png}")
    console.print(f"{escape(str(out))}: the learned frame's alignment from {escape(str(photo))} (score "
                  f"{best.score:.3f}); check {escape(str(png))}, then `pipeline predict --alignment "
                  f"{escape(str(out))} ...`")


if __name__ == "__main__":  # pragma: no cover
    app()

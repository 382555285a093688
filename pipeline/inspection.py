"""``pipeline inspect``: summaries of artifacts (Parquet, NPZ, manifest.json, folders) and view contact sheets."""

from __future__ import annotations

import math
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console
from rich.markup import escape
from rich.table import Table

__all__ = ["resolve_artifact", "inspect_path", "manifest_lines", "contact_sheet", "views_contact_sheet",
           "label_height"]


def resolve_artifact(target: str, root: Path) -> Path:
    """A path as given, else relative to the workspace, else under ``artifacts/`` (``generate/views.parquet``,
    or a stage name for its folder)."""
    for candidate in (Path(target), root / target, root / "artifacts" / target):
        if candidate.exists():
            return candidate
    from schemas.parquet import ArtifactError

    raise ArtifactError(f"{target}: no such artifact (looked in ., {root} and {root / 'artifacts'})")


def inspect_path(path: Path, console: Console, rows: int = 5) -> None:
    if path.is_dir():
        _inspect_dir(path, console)
    elif path.suffix == ".parquet":
        _inspect_parquet(path, console, rows)
    elif path.suffix == ".npz":
        _inspect_npz(path, console)
    elif path.name == "manifest.json":
        from schemas.manifest import read_manifest

        for line in manifest_lines(read_manifest(path)):
            console.print(line)
    elif path.suffix == ".json":
        console.print_json(path.read_text())
    elif path.suffix == ".csv":
        _inspect_csv(path, console, rows)
    else:
        from schemas.parquet import ArtifactError

        raise ArtifactError(f"{path}: don't know how to inspect '{path.suffix or path.name}' files "
                            "(Parquet, NPZ, manifest.json, JSON, CSV or a folder)")


# ------------------------------------------------------------------------------------------------ tables


def _short(value: Any, limit: int = 40) -> str:
    if isinstance(value, float):
        text = f"{value:.4g}"
    elif isinstance(value, list):
        inner = ", ".join(_short(v, 10) for v in value[:4])
        text = f"[{inner}{', …' if len(value) > 4 else ''}] ({len(value)})"
    else:
        text = str(value)
    return text if len(text) <= limit else text[: limit - 1] + "…"


def _inspect_parquet(path: Path, console: Console, rows: int) -> None:
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    from schemas.parquet import ArtifactError

    try:
        table = pq.read_table(path)
    except Exception as exc:  # noqa: BLE001  (pyarrow raises several types)
        raise ArtifactError(f"{path}: not a readable Parquet file ({exc})") from exc
    meta = {k.decode(): v.decode() for k, v in (table.schema.metadata or {}).items() if not k.startswith(b"ARROW")}
    model = meta.get("model")
    title = f"{path}: Parquet, {table.num_rows} rows, {table.num_columns} columns"
    if model:
        title += f" (model {model}, schema version {meta.get('schema_version', '?')})"
    console.print(f"[bold]{escape(title)}[/bold]")
    console.print(f"rows: {table.num_rows}")
    console.print("schema:")
    for field in table.schema:
        console.print(escape(f"  {field.name}: {field.type}{'' if field.nullable else ' (not null)'}"))
    if table.num_rows:
        shown = table.slice(0, rows).to_pylist()
        head = Table(title=f"first {len(shown)} rows (one column per row)")
        head.add_column("column", no_wrap=True)
        for i in range(len(shown)):
            head.add_column(str(i), overflow="fold")
        for name in table.column_names:
            head.add_row(escape(name), *(escape(_short(record[name], 24)) for record in shown))
        console.print(head)
    numeric = [f.name for f in table.schema if _is_numeric(f.type)]
    if numeric and table.num_rows:
        summary = Table(title="numeric columns")
        for col in ("column", "min", "max", "mean", "nulls"):
            summary.add_column(col)
        for name in numeric:
            column = table.column(name)
            stats = pc.min_max(column)
            mean = pc.mean(column).as_py()
            summary.add_row(escape(name), _short(stats["min"].as_py()), _short(stats["max"].as_py()),
                            _short(mean) if mean is not None else "-", str(column.null_count))
        console.print(summary)
    for name in table.column_names:
        if _is_string(table.schema.field(name).type) and table.num_rows:
            distinct = pc.count_distinct(table.column(name)).as_py()
            console.print(f"  {escape(name)}: {distinct} distinct")


def _is_numeric(dtype) -> bool:
    import pyarrow as pa

    return pa.types.is_integer(dtype) or pa.types.is_floating(dtype) or pa.types.is_boolean(dtype)


def _is_string(dtype) -> bool:
    import pyarrow as pa

    return pa.types.is_string(dtype) or pa.types.is_large_string(dtype)


def _inspect_npz(path: Path, console: Console) -> None:
    import zipfile

    from schemas.parquet import ArtifactError

    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as exc:
        raise ArtifactError(f"{path}: not a readable NPZ file ({exc})") from exc
    console.print(f"[bold]{escape(str(path))}: NPZ, {len(arrays)} arrays[/bold]")
    for key, arr in arrays.items():
        if arr.size and (np.issubdtype(arr.dtype, np.number) or arr.dtype == bool):
            lo, hi = _short(arr.min().item()), _short(arr.max().item())
        else:
            lo = hi = "-"
        console.print(f"  {escape(key)}: shape {tuple(arr.shape)} dtype {arr.dtype} min {lo} max {hi}")


def _inspect_csv(path: Path, console: Console, rows: int) -> None:
    import csv

    with open(path, newline="") as fh:
        records = list(csv.reader(fh))
    header, body = (records[0], records[1:]) if records else ([], [])
    console.print(f"[bold]{escape(str(path))}: CSV, {len(body)} rows[/bold]")
    console.print(escape(f"columns: {', '.join(header)}"))
    for record in body[:rows]:
        console.print(escape("  " + ", ".join(record)))


def _inspect_dir(path: Path, console: Console) -> None:
    files = [p for p in path.rglob("*") if p.is_file()]
    by_ext = Counter(p.suffix or p.name for p in files)
    size = sum(p.stat().st_size for p in files)
    console.print(f"[bold]{escape(str(path))}: folder, {len(files)} files, {size / 1e6:.2f} MB[/bold]")
    for ext, count in sorted(by_ext.items()):
        console.print(f"  {escape(ext)}: {count}")
    manifest = path / "manifest.json"
    if manifest.is_file():
        from schemas.manifest import read_manifest

        for line in manifest_lines(read_manifest(manifest)):
            console.print(line)


def run_seconds(stage_dir: Path) -> float | None:
    """The wall time of a stage's last run, from ``run_info.json`` (kept out of the DVC-tracked manifest)."""
    import json

    try:
        return float(json.loads((Path(stage_dir) / "run_info.json").read_text())["seconds"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def reason_kind(reason: str) -> str:
    """A rejection reason without its per-file detail ("corrupt or truncated image (…)" → the part before " (")."""
    return reason.split(" (", 1)[0]


def manifest_lines(manifest, seconds: float | None = None) -> list[str]:
    """A few lines for a StageManifest: counts, rejected (grouped by kind of reason), time."""
    counts = ", ".join(f"{k} {v}" for k, v in manifest.counts.items()) or "no counts"
    took = f"{seconds:.1f} s" if seconds is not None else "time unknown"
    lines = [f"[bold]{escape(manifest.stage)}[/bold]: {escape(counts)}; {len(manifest.outputs)} output files; "
             f"{took}; config {manifest.config_hash[:12]}"]
    if manifest.rejected:
        reasons = Counter(reason_kind(r.reason) for r in manifest.rejected)
        lines.append(f"  [yellow]rejected {len(manifest.rejected)}[/yellow]: " +
                     escape("; ".join(f"{reason} ×{n}" for reason, n in reasons.most_common())))
        for r in manifest.rejected[:10]:
            lines.append(f"    {escape(r.item_id)}: {escape(r.reason)}")
        if len(manifest.rejected) > 10:
            lines.append(f"    … and {len(manifest.rejected) - 10} more (manifest.json lists them all)")
    else:
        lines.append("  rejected 0")
    return lines


# ---------------------------------------------------------------------------------------------- contact sheet


def label_height(thumb: int) -> int:
    """Height in pixels of the label strip under each thumbnail."""
    return max(14, thumb // 7)


def _font(size: int):
    from PIL import ImageFont

    try:
        import matplotlib

        ttf = Path(matplotlib.get_data_path()) / "fonts" / "ttf" / "DejaVuSans.ttf"
        if ttf.is_file():
            return ImageFont.truetype(str(ttf), size), True
    except Exception:  # noqa: BLE001
        pass
    try:
        return ImageFont.load_default(size=size), False
    except TypeError:
        return ImageFont.load_default(), False


def _fit(draw, text: str, font, width: int):
    """The font, shrunk until ``text`` fits in ``width`` pixels (when it is a scalable font)."""
    size = getattr(font, "size", None)
    while size and size > 6 and hasattr(font, "font_variant") and draw.textlength(text, font=font) > width:
        size -= 1
        font = font.font_variant(size=size)
    return font


def contact_sheet(images: np.ndarray, labels: list[str], cols: int, thumb: int = 128) -> np.ndarray:
    """Tile ``images`` (N,H,W,3) uint8 RGB, row-major, ``cols`` per row, each resized to ``thumb``×``thumb``
    with its label in a white strip below. Returns (rows·(thumb + label_height), cols·thumb, 3) uint8 RGB."""
    from PIL import Image, ImageDraw

    n = len(images)
    if n == 0:
        raise ValueError("no images for a contact sheet")
    rows = math.ceil(n / cols)
    strip = label_height(thumb)
    cell_h = thumb + strip
    sheet = Image.new("RGB", (cols * thumb, rows * cell_h), (255, 255, 255))
    draw = ImageDraw.Draw(sheet)
    font, unicode_ok = _font(max(8, strip - 4))
    for i, (img, label) in enumerate(zip(images, labels, strict=True)):
        r, c = divmod(i, cols)
        tile = Image.fromarray(np.ascontiguousarray(img)).convert("RGB")
        tile = tile.resize((thumb, thumb), Image.Resampling.LANCZOS if tile.width < thumb else Image.Resampling.BOX)
        x0, y0 = c * thumb, r * cell_h
        sheet.paste(tile, (x0, y0))
        text = label if unicode_ok else label.replace("Δ", "d").replace("°", "")
        font_fit = _fit(draw, text, font, thumb - 2)
        width = draw.textlength(text, font=font_fit)
        draw.text((x0 + max(1, (thumb - width) / 2), y0 + thumb + 1), text, fill=(0, 0, 0), font=font_fit)
        draw.rectangle([x0, y0, x0 + thumb - 1, y0 + cell_h - 1], outline=(200, 200, 200))
    return np.asarray(sheet)


def _grid_order(rows: list) -> tuple[list, int]:
    """Views as a Δel × Δaz grid (highest Δel on top, Δaz ascending) when they form a full grid, else in
    view order with ~√N columns. Returns (ordered rows, columns)."""
    azs = sorted({r.delta_azimuth_deg for r in rows})
    els = sorted({r.delta_elevation_deg for r in rows}, reverse=True)
    pairs = {(r.delta_elevation_deg, r.delta_azimuth_deg) for r in rows}
    if len(pairs) == len(rows) == len(azs) * len(els):
        ordered = sorted(rows, key=lambda r: (els.index(r.delta_elevation_deg), azs.index(r.delta_azimuth_deg)))
        return ordered, len(azs)
    ordered = sorted(rows, key=lambda r: r.view_index)
    return ordered, max(1, math.ceil(math.sqrt(len(rows))))


def views_contact_sheet(root: Path, object_id: str, stage: str = "generate", out: Path | None = None,
                        thumb: int = 128) -> Path:
    """Write the contact sheet of one object's view set (``artifacts/<stage>/views.parquet`` + its NPZ)."""
    from PIL import Image

    from schemas.generate import VIEWS_NPZ, ViewRow
    from schemas.io import atomic_path
    from schemas.npz import read_npz
    from schemas.parquet import ArtifactError, read_rows
    from stages.base import Workspace

    ws = Workspace(Path(root))
    table = ws.stage_dir(stage) / "views.parquet"
    all_rows = read_rows(table, ViewRow)
    rows = [r for r in all_rows if r.object_id == object_id]
    if not rows:
        known = sorted({r.object_id for r in all_rows})
        raise ArtifactError(f"{table}: no views of object '{object_id}'; objects: "
                            f"{', '.join(known[:10])}{', …' if len(known) > 10 else ''} ({len(known)})")
    npz_paths = {r.path for r in rows}
    if len(npz_paths) != 1:
        raise ArtifactError(f"{table}: object '{object_id}' has views in several files {sorted(npz_paths)}")
    images = read_npz(ws.resolve(rows[0].path), VIEWS_NPZ)["images"]
    bad = [r.view_index for r in rows if r.view_index >= len(images)]
    if bad:
        raise ArtifactError(f"{rows[0].path}: has {len(images)} views, but the table refers to view(s) {bad}")
    ordered, cols = _grid_order(rows)
    labels = [f"Δaz {r.delta_azimuth_deg:+.0f}° Δel {r.delta_elevation_deg:+.0f}°" for r in ordered]
    sheet = contact_sheet(images[[r.view_index for r in ordered]], labels, cols, thumb)
    if out is None:
        name = f"{object_id}_views.png" if stage == "generate" else f"{object_id}_{stage}_views.png"
        out = ws.root / "artifacts" / "inspect" / name
    with atomic_path(out, suffix=".png") as tmp:
        Image.fromarray(sheet).save(tmp, format="PNG")
    return Path(out)



def pose_overlay(root: Path, image_id: str, out: Path | None = None) -> Path:
    """Draw an image's ground-truth pose over it: the hidden shape's projected outline (synthetic source) and the
    object frame's axes (x red, y green, z blue), so a person can see that the conventions line up."""
    from PIL import Image

    from meshpose.imageio import read_image_rgb
    from meshpose.viz import draw_mesh_outline, draw_pose_axes
    from schemas.io import atomic_path
    from schemas.npz import read_npz
    from schemas.parquet import ArtifactError, read_rows
    from schemas.prepare import SHAPE_NPZ, GtPoseRow, HiddenInstanceRow, ImageRow
    from stages.base import Workspace

    ws = Workspace(Path(root))
    images = {r.image_id: r for r in read_rows(ws.stage_dir("prepare") / "images.parquet", ImageRow)}
    if image_id not in images:
        raise ArtifactError(f"{ws.stage_dir('prepare') / 'images.parquet'}: no image '{image_id}'")
    hidden = ws.hidden_dir("prepare")
    gt = {r.image_id: r for r in read_rows(hidden / "gt_poses.parquet", GtPoseRow)}
    if image_id not in gt:
        raise ArtifactError(f"{hidden / 'gt_poses.parquet'}: no ground truth for '{image_id}'")
    cams_path = hidden / "instances.parquet"
    if not cams_path.exists():
        raise ArtifactError(f"{cams_path}: missing; `inspect pose` needs the synthetic source's cameras")
    cam = {r.image_id: r for r in read_rows(cams_path, HiddenInstanceRow)}[image_id]
    g = gt[image_id]
    R = np.reshape(g.rotation, (3, 3))
    picture = read_image_rgb(ws.resolve(images[image_id].path)).image
    shape = read_npz(hidden / "shapes" / f"{cam.shape_id}.npz", SHAPE_NPZ)
    principal = (cam.principal_u, cam.principal_v)
    drawn = draw_mesh_outline(picture, shape["vertices"], shape["faces"], R, g.distance, cam.focal_px, principal)
    drawn = draw_pose_axes(drawn, R, g.distance, cam.focal_px, principal, box=False)
    out = out or ws.root / "artifacts" / "inspect" / f"{image_id}_pose.png"
    with atomic_path(out, suffix=".png") as tmp:
        Image.fromarray(drawn).save(tmp, format="PNG")
    return Path(out)


def headline_lines(root: Path) -> list[str]:
    """How well the estimator did, from ``artifacts/metrics.json``: one row per protocol (Acc30 averaged over
    every aligner image and with the seed-drawn one, Acc10, median) and where the numbers and pictures are."""
    import json

    from schemas.evaluate import Metrics

    path = Path(root) / "artifacts" / "metrics.json"
    try:
        metrics = Metrics.model_validate(json.loads(path.read_text()))
    except (OSError, ValueError):
        return []

    def pct(x) -> str:
        return "–" if x is None else f"{x:.3f}"

    lines = ["| protocol | Acc30 (mean over aligners) | Acc30 (seed's aligner) | Acc30 as is | Acc10 | median |",
             "|---|---|---|---|---|---|"]
    for r in metrics.results:
        over = r.acc30_over_aligners[0] if r.acc30_over_aligners else None
        seed = r.acc30_seed_aligned if r.acc30_seed_aligned is not None else r.acc30
        as_is = "aligned" if r.protocol == "zero_annotation" else pct(r.acc30)
        lines.append(f"| {r.protocol} | {pct(over)} | {pct(seed)} | {as_is} | {pct(r.acc10)} | "
                     f"{r.median_deg:.1f}° |")
    if metrics.ratio_to_upper_bound is not None:
        lines.append(f"zero-annotation / upper bound (mean over aligners): {metrics.ratio_to_upper_bound:.2f}")
    lines.append(f"numbers: {path}; pictures: {Path(root) / 'artifacts' / 'evaluate'} (errors.png, azimuth.png, "
                 "overlay_*.png); per-image predictions: artifacts/evaluate/predictions.parquet")
    return lines

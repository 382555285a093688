"""Pictures that explain results: error plots, pose overlays, contact sheets. All return or write PNGs."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from meshpose.geometry.pose import project_points

__all__ = ["error_histogram_png", "azimuth_scatter_png", "hull_profiles_png", "draw_pose_axes", "draw_mesh_outline",
           "draw_caption"]

CAPTION_HEIGHT_FRACTION = 0.05


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: str | Path) -> None:
    """savefig through a temp file + rename (an artifact is never half written)."""
    from schemas.io import atomic_path

    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, format="png", metadata={"Software": None})


def error_histogram_png(errors_by_label: dict[str, np.ndarray], path: str | Path) -> None:
    """Histogram of rotation errors (degrees) per protocol, with the 10° and 30° thresholds marked."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=100)
    bins = np.linspace(0, 180, 37)
    for label, errors in errors_by_label.items():
        ax.hist(np.asarray(errors), bins=bins, histtype="step", linewidth=1.5, label=label)
    for t in (10, 30):
        ax.axvline(t, color="grey", linestyle=":")
    ax.set_xlabel("rotation error (deg)")
    ax.set_ylabel("images")
    ax.legend(fontsize=8)
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)


def azimuth_scatter_png(true_deg, pred_deg, path: str | Path, title: str = "") -> None:
    """Predicted against true azimuth (degrees): the diagonal is right, the ±180° bands are front/back flips."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(4, 4), dpi=100)
    ax.scatter(np.mod(true_deg, 360), np.mod(pred_deg, 360), s=10)
    ax.plot([0, 360], [0, 360], color="grey", linewidth=0.8)
    ax.set_xlim(0, 360)
    ax.set_ylim(0, 360)
    ax.set_xlabel("true azimuth (deg)")
    ax.set_ylabel("predicted azimuth (deg)")
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)


def hull_profiles_png(rows: dict[str, list[np.ndarray]], length_axis, path: str | Path,
                      marks: dict[str, list[str]] | None = None, cell: float = 0.03) -> None:
    """Side silhouettes of aligned instance hulls, one row per alignment, one column per instance.

    rows: {label: Y arrays (P_i, 3) hull points in one common frame (z up, object units)}; length_axis: (2,)
    horizontal direction (x, y) of the objects' length in that frame; marks: {label: Y captions} drawn above the
    cells; cell: the silhouettes' pixel size (object units). A car turned front/back shows its cabin at the other
    end of its silhouette."""
    plt = _pyplot()
    u = np.asarray(length_axis, float)[:2]
    u = u / np.linalg.norm(u)
    labels = list(rows)
    cols = max(len(v) for v in rows.values())
    edges_l, edges_z = np.arange(-0.6, 0.6 + 1e-9, cell), np.arange(-0.45, 0.45 + 1e-9, cell)
    fig, axes = plt.subplots(len(labels), cols, figsize=(1.1 * cols, 1.0 * len(labels) + 0.3), dpi=100,
                             squeeze=False)
    for r, label in enumerate(labels):
        for c in range(cols):
            ax = axes[r, c]
            ax.set_xticks([])
            ax.set_yticks([])
            points = rows[label][c] if c < len(rows[label]) else np.zeros((0, 3))
            occupied, _, _ = np.histogram2d(points[:, 2], points[:, :2] @ u, bins=(edges_z, edges_l))
            ax.imshow(occupied > 0, origin="lower", cmap="Greys", extent=(-0.6, 0.6, -0.45, 0.45))
            if marks and label in marks and c < len(marks[label]):
                ax.set_title(marks[label][c], fontsize=7)
            if c == 0:
                ax.set_ylabel(label, fontsize=7)
    fig.tight_layout(pad=0.2)
    _save(fig, path)
    plt.close(fig)


def draw_pose_axes(image: np.ndarray, R: np.ndarray, distance: float, focal_px: float, principal,
                   extent=(0.25, 0.5, 0.2), box: bool = True, thickness: int = 2) -> np.ndarray:
    """Overlay the object frame's axes (x red, y green = length/back, z blue = up) and, optionally, the box of
    half-extents ``extent`` at rotation R (object→camera), camera distance ``distance`` (object units).

    image: (H, W, 3) uint8 RGB. Returns a copy with the drawing.
    """
    out = np.ascontiguousarray(image.copy())
    t = np.array([0.0, 0.0, -distance])
    pts = np.array([[0, 0, 0], [extent[0], 0, 0], [0, extent[1], 0], [0, 0, extent[2]]], float)
    if box:
        sx, sy, sz = extent
        corners = np.array([[x, y, z] for x in (-sx, sx) for y in (-sy, sy) for z in (-sz, sz)])
        uv, _ = project_points(corners, R, t, focal_px, np.asarray(principal, float))
        for i in range(8):
            for j in range(i + 1, 8):
                if bin(i ^ j).count("1") == 1:
                    cv2.line(out, _pt(uv[i]), _pt(uv[j]), (255, 255, 255), 1, cv2.LINE_AA)
                    cv2.line(out, _pt(uv[i]), _pt(uv[j]), (60, 60, 60), 1, cv2.LINE_AA)
    uv, _ = project_points(pts, R, t, focal_px, np.asarray(principal, float))
    for k, colour in zip((1, 2, 3), ((230, 30, 30), (30, 200, 30), (40, 80, 255)), strict=True):
        cv2.arrowedLine(out, _pt(uv[0]), _pt(uv[k]), colour, thickness, cv2.LINE_AA, tipLength=0.15)
    return out


def draw_caption(image: np.ndarray, text: str, height_fraction: float = CAPTION_HEIGHT_FRACTION) -> np.ndarray:
    """One line of ASCII ``text`` at the top left of an (H, W, 3) uint8 RGB image (a copy): white with a black
    outline, legible on any background; its capital height about ``height_fraction`` of the image's shorter
    side (at least 8 px), shrunk to fit the width.

    The outline is the same glyphs drawn at eight one-step offsets, not a thicker stroke: Hershey glyphs widen
    with their thickness, so a thick copy under a thin one would not line up."""
    out = np.ascontiguousarray(image.copy())
    H, W = out.shape[:2]
    font = cv2.FONT_HERSHEY_SIMPLEX
    (w1, h1), _ = cv2.getTextSize(text, font, 1.0, 1)
    scale = max(8.0, height_fraction * min(H, W)) / h1
    thickness = max(1, round(scale * 1.6))
    width = cv2.getTextSize(text, font, scale, thickness)[0][0]
    margin = max(2, round(0.3 * h1 * scale))
    if width > W - 2 * margin:
        scale *= (W - 2 * margin) / width
        thickness = max(1, round(scale * 1.6))
    step = max(1, round(thickness * 0.75))
    (_, th), _ = cv2.getTextSize(text, font, scale, thickness)
    org = (margin, margin + th)
    for dx in (-step, 0, step):
        for dy in (-step, 0, step):
            if dx or dy:
                cv2.putText(out, text, (org[0] + dx, org[1] + dy), font, scale, (0, 0, 0), thickness, cv2.LINE_AA)
    cv2.putText(out, text, org, font, scale, (255, 255, 255), thickness, cv2.LINE_AA)
    return out


def _pt(uv) -> tuple[int, int]:
    # Pixel-centre convention: a point at (u, v) lies in pixel column u − 0.5, row v − 0.5.
    return int(round(uv[0] - 0.5)), int(round(uv[1] - 0.5))


def draw_mesh_outline(image: np.ndarray, vertices: np.ndarray, faces: np.ndarray, R: np.ndarray, distance: float,
                      focal_px: float, principal, colour=(255, 0, 255), thickness: int = 1) -> np.ndarray:
    """Overlay the outline of a mesh (object frame, (V,3) / (F,3)) projected at rotation R (object→camera),
    camera distance ``distance``, focal and principal point in pixels: the silhouette's contour, so a person can
    check that the pose conventions line up with the picture. image: (H, W, 3) uint8 RGB → a copy."""
    out = np.ascontiguousarray(image.copy())
    uv, depth = project_points(np.asarray(vertices, float), R, np.array([0.0, 0.0, -distance]), focal_px,
                               np.asarray(principal, float))
    mask = np.zeros(out.shape[:2], np.uint8)
    front = depth > 1e-3
    for face in np.asarray(faces):
        if front[face].all():
            cv2.fillPoly(mask, [np.round(uv[face] - 0.5).astype(np.int32)], 255)
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(out, contours, -1, colour, thickness, cv2.LINE_AA)
    return out

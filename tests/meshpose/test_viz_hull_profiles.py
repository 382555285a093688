"""The hull-alignment picture: one cell per instance and row, each the side silhouette of its points along the
given length axis — a hull turned 180° about up shows its tall end on the other side."""

import cv2
import numpy as np

from meshpose.viz import hull_profiles_png


def _wedge() -> np.ndarray:
    """Points of a wedge along x: tall at x = +0.4, flat at x = −0.4 (object units, z up)."""
    g = np.linspace(-0.4, 0.4, 41)
    x, y, z = np.meshgrid(g, g[::4], np.linspace(-0.3, 0.3, 31), indexing="ij")
    keep = z <= -0.3 + 0.6 * (x + 0.4) / 0.8
    return np.stack([x[keep], y[keep], z[keep]], 1)


def _dark_share_by_half(path) -> tuple[float, float]:
    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    dark = image < 128
    rows = np.flatnonzero(dark.any(1))
    cols = np.flatnonzero(dark.any(0))
    cell = dark[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1]
    half = cell.shape[1] // 2
    return float(cell[:, :half].mean()), float(cell[:, half:].mean())


def test_a_turned_hull_puts_its_tall_end_on_the_other_side(tmp_path):
    wedge = _wedge()
    turned = wedge * [-1, -1, 1]
    hull_profiles_png({"as is": [wedge]}, (1.0, 0.0), tmp_path / "a.png")
    hull_profiles_png({"turned": [turned]}, (1.0, 0.0), tmp_path / "b.png", marks={"turned": ["x"]})
    left_a, right_a = _dark_share_by_half(tmp_path / "a.png")
    left_b, right_b = _dark_share_by_half(tmp_path / "b.png")
    assert right_a > left_a and left_b > right_b


def test_one_cell_per_instance_and_row(tmp_path):
    wedge = _wedge()
    hull_profiles_png({"a": [wedge] * 3, "b": [wedge, wedge, np.zeros((0, 3))]}, (0.0, 1.0), tmp_path / "c.png")
    hull_profiles_png({"a": [wedge]}, (0.0, 1.0), tmp_path / "d.png")
    wide, single = cv2.imread(str(tmp_path / "c.png")), cv2.imread(str(tmp_path / "d.png"))
    assert wide.shape[1] == 3 * single.shape[1] and wide.shape[0] > 1.5 * single.shape[0]

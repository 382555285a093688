"""Procedural object shapes in the PASCAL3D+ object frame.

Object frame: z up, the object's length along y, its front towards −y, unit scale (the longest
bounding-box extent is 1) and the bounding box centred at the origin (so the bottom is *not* at z = 0).

Each generator builds a coarse mesh from trimesh primitives (boxes, cylinders, cones, convex hulls of a
few points) with per-instance variation drawn from ``numpy.random.default_rng(seed)``, and colours the
parts so that the front (−y) is distinguishable from the back (+y): the pose-estimation method needs
views whose appearance is not front/back symmetric, otherwise azimuth a and a + π are indistinguishable.
Colours never reach pure white, so an object pixel on a white background is never 255 in all channels.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import trimesh

__all__ = ["Shape", "make_shape", "normalize_to_object_frame", "CATEGORY_GENERATORS"]

# Part colours (RGB in [0, 1]); each stays below 1 in at least one channel.
HEADLIGHT = (1.0, 0.95, 0.65)
TAIL_LIGHT = (0.85, 0.05, 0.05)
WINDSCREEN = (0.55, 0.82, 0.95)
REAR_WINDOW = (0.10, 0.12, 0.18)
SIDE_WINDOW = (0.22, 0.28, 0.36)
TYRE = (0.07, 0.07, 0.07)
DOOR = (0.12, 0.12, 0.14)
CAR_PAINTS = ((0.75, 0.76, 0.78), (0.15, 0.30, 0.65), (0.20, 0.45, 0.25), (0.30, 0.30, 0.32),
              (0.90, 0.88, 0.82), (0.55, 0.45, 0.30), (0.10, 0.55, 0.60))
BUS_PAINTS = ((0.95, 0.75, 0.10), (0.88, 0.88, 0.85), (0.15, 0.35, 0.70), (0.20, 0.55, 0.30), (0.90, 0.50, 0.10))
PLANE_PAINTS = ((0.92, 0.92, 0.93), (0.80, 0.82, 0.85), (0.70, 0.72, 0.76))
PLANE_ACCENTS = ((0.80, 0.10, 0.15), (0.10, 0.25, 0.65), (0.95, 0.60, 0.05), (0.10, 0.50, 0.30))


@dataclass(frozen=True, eq=False)
class Shape:
    """A coloured triangle mesh in the object frame.

    Attributes:
        name: instance name (e.g. ``"car_0007"`` or a file stem).
        category: object category (e.g. ``"car"``).
        vertices: (V, 3) float32, object frame (z up, length along y, front −y), longest extent 1, bbox centred.
        faces: (F, 3) int64 vertex indices into ``vertices``.
        face_colors: (F, 3) float32 RGB in [0, 1], one colour per face.
    """

    name: str
    category: str
    vertices: np.ndarray
    faces: np.ndarray
    face_colors: np.ndarray

    def __post_init__(self):
        v, f, c = self.vertices, self.faces, self.face_colors
        if v.ndim != 2 or v.shape[1] != 3 or v.dtype != np.float32:
            raise ValueError(f"vertices must be (V, 3) float32, got {v.shape} {v.dtype}")
        if f.ndim != 2 or f.shape[1] != 3 or f.dtype != np.int64:
            raise ValueError(f"faces must be (F, 3) int64, got {f.shape} {f.dtype}")
        if c.shape != f.shape or c.dtype != np.float32:
            raise ValueError(f"face_colors must be (F, 3) float32 like faces {f.shape}, got {c.shape} {c.dtype}")
        if len(f) and (f.min() < 0 or f.max() >= len(v)):
            raise ValueError("faces index outside the vertex array")

    @property
    def num_faces(self) -> int:
        return len(self.faces)


def normalize_to_object_frame(vertices: np.ndarray) -> np.ndarray:
    """Centre the bounding box at the origin and scale so the longest extent is 1 (no rotation).

    vertices: (V, 3) any float. Returns (V, 3) float32.
    """
    v = np.asarray(vertices, dtype=np.float64)
    lo, hi = v.min(0), v.max(0)
    extent = float((hi - lo).max())
    if not np.isfinite(extent) or extent <= 0:
        raise ValueError("degenerate mesh: zero or non-finite extent")
    return ((v - (lo + hi) / 2) / extent).astype(np.float32)


# ---------------------------------------------------------------------------------------------- parts
Part = tuple[trimesh.Trimesh, np.ndarray]  # mesh and its (F, 3) face colours


def _colored(mesh: trimesh.Trimesh, color) -> Part:
    color = np.asarray(color, dtype=np.float32)
    colors = np.broadcast_to(color, (len(mesh.faces), 3)) if color.ndim == 1 else color
    return mesh, np.asarray(colors, dtype=np.float32)


def _box(extents, center, color) -> Part:
    return _colored(trimesh.creation.box(extents=extents, transform=trimesh.transformations.translation_matrix(center)),
                    color)


def _rotated(mesh: trimesh.Trimesh, angle: float, axis, center) -> trimesh.Trimesh:
    """Rotate about the mesh's local origin by ``angle`` (radians) about ``axis``, then move to ``center``."""
    T = trimesh.transformations.translation_matrix(center) @ trimesh.transformations.rotation_matrix(angle, axis)
    return mesh.copy().apply_transform(T)


def _wheel(radius: float, width: float, center, sections: int = 12) -> Part:
    """A tyre: a cylinder whose axis is x."""
    cyl = trimesh.creation.cylinder(radius=radius, height=width, sections=sections)
    return _colored(_rotated(cyl, np.pi / 2, (0, 1, 0), center), TYRE)


def _cylinder_along_y(radius: float, length: float, center, color, sections: int = 14) -> Part:
    cyl = trimesh.creation.cylinder(radius=radius, height=length, sections=sections)
    return _colored(_rotated(cyl, np.pi / 2, (1, 0, 0), center), color)


def _cone_along_y(radius: float, length: float, base_y: float, z: float, towards: int, color,
                  sections: int = 14) -> Part:
    """A cone with its base (radius) at y = base_y and its apex ``length`` away, towards −y (−1) or +y (+1)."""
    cone = trimesh.creation.cone(radius=radius, height=length, sections=sections)  # base z=0, apex +z
    # Rx(+π/2) maps +z to −y; Rx(−π/2) maps +z to +y.
    return _colored(_rotated(cone, -towards * np.pi / 2, (1, 0, 0), (0.0, base_y, z)), color)


def _window_colors_by_normal(mesh: trimesh.Trimesh, body) -> np.ndarray:
    """Cabin faces coloured by their normal: −y windscreen (bright), +y rear window (dark), ±x side windows,
    roof and floor in the body colour. Returns (F, 3) float32."""
    n = mesh.face_normals
    colors = np.tile(np.asarray(body, np.float32), (len(n), 1))
    colors[np.abs(n[:, 0]) > 0.6] = SIDE_WINDOW
    colors[n[:, 1] < -0.3] = WINDSCREEN
    colors[n[:, 1] > 0.3] = REAR_WINDOW
    return colors


def _jitter(rng: np.random.Generator, color, amount: float = 0.05) -> np.ndarray:
    return np.clip(np.asarray(color) + rng.uniform(-amount, amount, 3), 0.0, 0.95)


def _pick(rng: np.random.Generator, palette) -> np.ndarray:
    return np.asarray(palette[int(rng.integers(len(palette)))], dtype=np.float64)


def _lights(width: float, body_length: float, z: float, height: float, inset: float) -> list[Part]:
    """Headlights at the front (−y) and red tail lights at the back (+y), one pair each."""
    ext = (0.18 * width, 0.02, height)
    parts = []
    for side in (-1.0, 1.0):
        x = side * (width / 2 - inset)
        parts.append(_box(ext, (x, -body_length / 2 - 0.005, z), HEADLIGHT))
        parts.append(_box(ext, (x, body_length / 2 + 0.005, z), TAIL_LIGHT))
    return parts


def _assemble(name: str, category: str, parts: list[Part]) -> Shape:
    mesh = trimesh.util.concatenate([m for m, _ in parts])
    colors = np.concatenate([c for _, c in parts]).astype(np.float32)
    return Shape(name=name, category=category, vertices=normalize_to_object_frame(mesh.vertices),
                 faces=np.asarray(mesh.faces, dtype=np.int64), face_colors=np.clip(colors, 0.0, 1.0))


# ------------------------------------------------------------------------------------------ generators
def make_car(seed: int) -> Shape:
    """A sedan-like car: body box, trapezoidal cabin offset towards the back (bright windscreen in front,
    dark rear window), headlights at −y, red tail lights at +y, four dark wheels. About 260 faces."""
    rng = np.random.default_rng(seed)
    length, width = 1.0, rng.uniform(0.38, 0.48)
    body_h, wheel_r = rng.uniform(0.15, 0.22), rng.uniform(0.07, 0.10)
    body_z0 = 0.8 * wheel_r
    paint = _jitter(rng, _pick(rng, CAR_PAINTS))
    parts = [_box((width, length, body_h), (0, 0, body_z0 + body_h / 2), paint)]

    cab_len, cab_h = rng.uniform(0.40, 0.55) * length, rng.uniform(0.13, 0.20)
    cab_y = rng.uniform(0.05, 0.15) * length  # offset towards the back
    windscreen_run = rng.uniform(0.20, 0.30) * cab_len  # the windscreen slopes more than the rear window
    rear_run = rng.uniform(0.05, 0.12) * cab_len
    z0, z1 = body_z0 + body_h, body_z0 + body_h + cab_h
    y0, y1 = cab_y - cab_len / 2, cab_y + cab_len / 2
    w0, w1 = 0.46 * width, 0.40 * width
    corners = [(sx * w0, y, z0) for sx in (-1, 1) for y in (y0, y1)]
    corners += [(sx * w1, y, z1) for sx in (-1, 1) for y in (y0 + windscreen_run, y1 - rear_run)]
    cabin = trimesh.convex.convex_hull(np.array(corners))
    parts.append((cabin, _window_colors_by_normal(cabin, paint)))

    parts += _lights(width, length, body_z0 + 0.65 * body_h, 0.25 * body_h, inset=0.14 * width)
    wheelbase = rng.uniform(0.55, 0.70) * length
    tyre_w = rng.uniform(0.10, 0.14) * width
    for sx in (-1, 1):
        for sy in (-1, 1):
            parts.append(_wheel(wheel_r, tyre_w, (sx * (width / 2 - tyre_w / 2 + 0.01), sy * wheelbase / 2, wheel_r)))
    return _assemble(f"car_{seed:04d}", "car", parts)


def make_bus(seed: int) -> Shape:
    """A bus: tall box, large windscreen at the front (−y), a destination sign above it, a door on the
    right-hand side (−x, near the front), side window strips, head/tail lights, four wheels. About 330 faces."""
    rng = np.random.default_rng(seed)
    length, width, height = 1.0, rng.uniform(0.22, 0.28), rng.uniform(0.27, 0.36)
    wheel_r = rng.uniform(0.045, 0.06)
    z0 = 0.9 * wheel_r
    paint = _jitter(rng, _pick(rng, BUS_PAINTS))
    parts = [_box((width, length, height), (0, 0, z0 + height / 2), paint)]
    front, back = -length / 2, length / 2
    screen_h = rng.uniform(0.35, 0.45) * height
    screen_z = z0 + 0.84 * height - screen_h / 2
    parts.append(_box((0.9 * width, 0.01, screen_h), (0, front - 0.005, screen_z), WINDSCREEN))
    parts.append(_box((0.6 * width, 0.012, 0.06 * height), (0, front - 0.006, z0 + 0.95 * height), (0.95, 0.55, 0.05)))
    parts.append(_box((0.8 * width, 0.01, 0.2 * height), (0, back + 0.005, z0 + 0.75 * height), REAR_WINDOW))

    door_len, door_y = rng.uniform(0.07, 0.10) * length, front + rng.uniform(0.08, 0.12) * length
    parts.append(_box((0.012, door_len, 0.75 * height), (-width / 2 - 0.006, door_y, z0 + 0.4 * height), DOOR))
    win_h, win_z = rng.uniform(0.2, 0.3) * height, z0 + 0.72 * height
    win_start_right = door_y + door_len / 2 + 0.02
    win_start_left = front + 0.08
    win_end = back - rng.uniform(0.04, 0.1)
    for sx, start in ((-1, win_start_right), (1, win_start_left)):
        parts.append(_box((0.01, win_end - start, win_h), (sx * (width / 2 + 0.005), (start + win_end) / 2, win_z),
                          SIDE_WINDOW))
    parts += _lights(width, length, z0 + 0.15 * height, 0.08 * height, inset=0.14 * width)
    axles = (front + rng.uniform(0.13, 0.18) * length, back - rng.uniform(0.18, 0.25) * length)
    for sx in (-1, 1):
        for y in axles:
            parts.append(_wheel(wheel_r, 0.12 * width, (sx * (width / 2 - 0.05 * width), y, wheel_r)))
    return _assemble(f"bus_{seed:04d}", "bus", parts)


def make_aeroplane(seed: int) -> Shape:
    """An airliner: cylindrical fuselage along y, dark nose cone and cockpit windows at the front (−y), a
    tapering tail cone with a coloured vertical fin and horizontal stabilisers at the back (+y), swept
    wings, optionally two engines. About 300 faces."""
    rng = np.random.default_rng(seed)
    body_len, radius = rng.uniform(0.70, 0.80), rng.uniform(0.045, 0.07)
    nose_len, tail_len = rng.uniform(0.08, 0.14), rng.uniform(0.12, 0.18)
    paint, accent = _jitter(rng, _pick(rng, PLANE_PAINTS), 0.03), _jitter(rng, _pick(rng, PLANE_ACCENTS))
    front, back = -body_len / 2, body_len / 2
    parts = [_cylinder_along_y(radius, body_len, (0, 0, 0), paint),
             _cone_along_y(radius, nose_len, front, 0.0, -1, (0.15, 0.15, 0.18)),
             _cone_along_y(radius, tail_len, back, 0.0, +1, paint),
             _box((1.2 * radius, 0.05, 0.5 * radius), (0, front + 0.02, 0.75 * radius), (0.08, 0.12, 0.30))]

    span, chord = rng.uniform(0.75, 1.05), rng.uniform(0.12, 0.18)
    sweep = np.deg2rad(rng.uniform(5.0, 35.0))
    wing_y, wing_z = rng.uniform(-0.06, 0.04), -0.4 * radius
    half = trimesh.creation.box(extents=(span / 2, chord, 0.02))
    for sx in (-1, 1):
        # rotate a half-wing about its root so the tip is swept back (+y) on both sides
        wing = half.copy().apply_translation((sx * span / 4, 0, 0))
        parts.append(_colored(_rotated(wing, sx * sweep, (0, 0, 1), (0, wing_y, wing_z)), paint))
    stab_span = rng.uniform(0.25, 0.35)
    parts.append(_box((stab_span, 0.07, 0.015), (0, back + 0.6 * tail_len, 0.2 * radius), paint))
    fin_h, fin_sweep = rng.uniform(0.12, 0.18), np.deg2rad(rng.uniform(20.0, 40.0))
    fin = trimesh.creation.box(extents=(0.015, 0.09, fin_h)).apply_translation((0, 0, fin_h / 2))
    parts.append(_colored(_rotated(fin, -fin_sweep, (1, 0, 0), (0, back + 0.45 * tail_len, 0.5 * radius)), accent))
    if rng.random() < 0.7:
        for sx in (-1, 1):
            x = sx * rng.uniform(0.25, 0.35) * span / 2
            parts.append(_cylinder_along_y(0.45 * radius, 0.12, (x, wing_y - 0.04 + abs(x) * np.tan(sweep),
                                                                 wing_z - 0.7 * radius), accent, sections=10))
    return _assemble(f"aeroplane_{seed:04d}", "aeroplane", parts)


CATEGORY_GENERATORS: dict[str, Callable[[int], Shape]] = {
    "car": make_car,
    "bus": make_bus,
    "aeroplane": make_aeroplane,
}


def make_shape(category: str, seed: int) -> Shape:
    """A procedural instance of ``category`` (a key of :data:`CATEGORY_GENERATORS`), deterministic per ``seed``."""
    try:
        generator = CATEGORY_GENERATORS[category]
    except KeyError:
        raise ValueError(f"unknown category {category!r}; known: {sorted(CATEGORY_GENERATORS)}") from None
    return generator(int(seed))

"""One appearance model per category, applied the same way to every shape — procedural or a CAD mesh.

Only the geometry decides where a part is: each face is placed by its centroid in box coordinates of the object
frame (height h = (z − z_min)/H ∈ [0, 1], length l = (y − y_min)/L ∈ [0, 1] with l = 0 the front (−y), and side
w = |x|/(W/2) ∈ [0, 1]) and by its outward normal. Paint comes from a palette of real object colours — white,
silver, grey and black included, which stand out little from a white background — and every part gets a little
per-face brightness texture. Front and back differ only where real objects differ: a car's white or amber
headlights and its grille at the front, red tail lights and a number plate at the back; a bus's destination sign
and windscreen at the front; an aeroplane's cockpit at the front and its tail fin at the back. Glass is dark on
both ends (no bright windscreen against a dark rear window).

Sources: the car palette's weights follow the annual automotive colour-popularity surveys, in which white,
black, grey and silver make up about three quarters of new cars (estimate of the shares); the part layouts
(beltline near 55–60 % of a car's height, lights at the two ends of the length, wheels near 20 % and 80 % of it)
are estimates from common car, bus and airliner proportions.
"""

from __future__ import annotations

import numpy as np

__all__ = ["PALETTES", "paint_shape", "face_geometry"]

# (RGB in [0, 1], weight): real colour distributions (see the module docstring); nothing reaches pure white.
PALETTES: dict[str, tuple[tuple[tuple[float, float, float], float], ...]] = {
    "car": (((0.92, 0.92, 0.91), 0.30), ((0.08, 0.08, 0.09), 0.20), ((0.45, 0.46, 0.48), 0.17),
            ((0.72, 0.73, 0.75), 0.10), ((0.12, 0.22, 0.50), 0.09), ((0.60, 0.07, 0.08), 0.08),
            ((0.20, 0.35, 0.22), 0.02), ((0.55, 0.45, 0.32), 0.02), ((0.85, 0.55, 0.10), 0.02)),
    "bus": (((0.92, 0.92, 0.90), 0.30), ((0.95, 0.75, 0.10), 0.20), ((0.70, 0.10, 0.10), 0.15),
            ((0.15, 0.30, 0.65), 0.15), ((0.20, 0.50, 0.30), 0.10), ((0.72, 0.73, 0.75), 0.10)),
    "aeroplane": (((0.93, 0.93, 0.94), 0.60), ((0.78, 0.80, 0.82), 0.25), ((0.55, 0.57, 0.60), 0.10),
                  ((0.15, 0.25, 0.55), 0.05)),
}
ACCENTS = ((0.80, 0.10, 0.15), (0.10, 0.25, 0.65), (0.95, 0.60, 0.05), (0.10, 0.50, 0.30), (0.15, 0.15, 0.18))
GLASS = (0.13, 0.16, 0.20)
RUBBER = (0.06, 0.06, 0.065)
UNDERBODY = (0.14, 0.14, 0.15)
GRILLE = (0.10, 0.10, 0.11)
PLATE = (0.86, 0.86, 0.82)
HEADLIGHTS = ((0.93, 0.93, 0.88), (0.95, 0.85, 0.55))  # white or amber-tinted lenses
TAIL_LIGHT = (0.70, 0.06, 0.07)
SIGN = (0.95, 0.60, 0.10)
METAL = (0.62, 0.63, 0.65)


def face_geometry(vertices: np.ndarray, faces: np.ndarray) -> dict[str, np.ndarray]:
    """Per-face box coordinates and outward unit normals of a mesh in the object frame.

    Returns {"h", "l", "w"} (F,) float64 in [0, 1] (height, length from the front, |side|) and "n" (F, 3)
    float64: face normals turned away from the mesh's centre (CAD meshes do not keep a consistent winding)."""
    v = np.asarray(vertices, np.float64)
    tri = v[np.asarray(faces)]
    centroid = tri.mean(1)
    lo, hi = v.min(0), v.max(0)
    size = np.maximum(hi - lo, 1e-9)
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    outward = np.sum(n * (centroid - (lo + hi) / 2), axis=1) < 0
    n[outward] *= -1
    return {"h": (centroid[:, 2] - lo[2]) / size[2], "l": (centroid[:, 1] - lo[1]) / size[1],
            "w": np.abs(centroid[:, 0] - (lo[0] + hi[0]) / 2) / (size[0] / 2), "n": n}


def _pick(rng: np.random.Generator, palette) -> np.ndarray:
    colours = np.array([c for c, _ in palette], np.float64)
    weights = np.array([w for _, w in palette], np.float64)
    return colours[rng.choice(len(colours), p=weights / weights.sum())]


def _car(g, rng, colors) -> None:
    h, l, w, n = g["h"], g["l"], g["w"], g["n"]
    colors[(h < 0.15) & (n[:, 2] < -0.3)] = UNDERBODY
    wheel_zone = ((np.abs(l - 0.2) < 0.12) | (np.abs(l - 0.8) < 0.12)) & (h < 0.36) & (w > 0.55)
    colors[wheel_zone] = RUBBER
    colors[(h > 0.58) & (np.abs(n[:, 2]) < 0.85)] = GLASS
    ends = (h > 0.3) & (h < 0.62) & (w > 0.45)
    colors[ends & (l < 0.05)] = HEADLIGHTS[int(rng.integers(len(HEADLIGHTS)))]
    colors[ends & (l > 0.95)] = TAIL_LIGHT
    colors[(l < 0.04) & (h > 0.18) & (h < 0.42) & (w < 0.45)] = GRILLE
    colors[(l > 0.96) & (h > 0.28) & (h < 0.42) & (w < 0.28)] = PLATE


def _bus(g, rng, colors) -> None:
    h, l, w, n = g["h"], g["l"], g["w"], g["n"]
    colors[(h < 0.1) & (n[:, 2] < -0.3)] = UNDERBODY
    colors[((np.abs(l - 0.15) < 0.07) | (np.abs(l - 0.78) < 0.07)) & (h < 0.25) & (w > 0.6)] = RUBBER
    colors[(np.abs(n[:, 0]) > 0.6) & (h > 0.5) & (h < 0.85) & (l > 0.04) & (l < 0.96)] = GLASS
    colors[(l < 0.03) & (h > 0.38) & (h < 0.9)] = GLASS
    colors[(l > 0.97) & (h > 0.6) & (h < 0.88)] = GLASS
    colors[(l < 0.03) & (h >= 0.9)] = SIGN
    ends = (h > 0.08) & (h < 0.22) & (w > 0.6)
    colors[ends & (l < 0.03)] = HEADLIGHTS[0]
    colors[ends & (l > 0.97)] = TAIL_LIGHT


def _aeroplane(g, rng, colors) -> None:
    h, l, w, n = g["h"], g["l"], g["w"], g["n"]
    accent = np.asarray(ACCENTS[int(rng.integers(len(ACCENTS)))])
    colors[(l > 0.78) & (h > 0.55) & (w < 0.06)] = accent  # the tail fin: the airline's livery
    colors[(l < 0.1) & (h > 0.45) & (w < 0.08) & (n[:, 2] > 0.2)] = GLASS  # cockpit windows
    colors[(l < 0.025)] = UNDERBODY  # the radome
    colors[(h < 0.3) & (w > 0.15) & (w < 0.55) & (l < 0.6)] = METAL  # engines hang below the wings


PAINTERS = {"car": _car, "bus": _bus, "aeroplane": _aeroplane}


def paint_shape(vertices: np.ndarray, faces: np.ndarray, category: str, rng: np.random.Generator,
                texture: float = 0.04) -> np.ndarray:
    """Face colours (F, 3) float32 in [0, 0.97] of a mesh of ``category`` in the object frame.

    Paint drawn from :data:`PALETTES` (categories without a palette get the car's), parts placed from the
    geometry (module docstring), then a per-face brightness texture of relative amplitude ``texture``."""
    g = face_geometry(vertices, faces)
    colors = np.tile(_pick(rng, PALETTES.get(category, PALETTES["car"])), (len(faces), 1))
    PAINTERS.get(category, _car)(g, rng, colors)
    colors *= 1.0 + texture * rng.standard_normal((len(faces), 1))
    return np.clip(colors, 0.0, 0.97).astype(np.float32)

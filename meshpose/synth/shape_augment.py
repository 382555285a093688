"""Per-instance shape augmentation: so that a few CAD models (or procedural shapes) give many distinct instances.

An instance is its source shape with (1) an anisotropic scale of width and height against the length — real
cars' width/length ratio spans about ±8 % and their height/length about ±10 % around a model's (estimate, from
common car dimensions) — and (2) a smooth low-frequency deformation: a displacement field of three random
sinusoids of at most one period per object length, each of amplitude ``deform`` (fraction of the unit extent;
estimate), which bends and bulges the body without tearing it (neighbouring vertices move together). The result
is renormalised to the object frame (bounding box centred, longest extent 1, length along y kept). Faces and
their order are kept; colours are painted afterwards (meshpose.synth.appearance).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from meshpose.synth.shapes import Shape, normalize_to_object_frame

__all__ = ["ShapeAugmentation", "augment_shape"]


@dataclass(frozen=True)
class ShapeAugmentation:
    """width_sigma, height_sigma: std of the log-scale of width (x) and height (z) against the length (y);
    deform: amplitude of each of the three smooth displacement waves (object units, unit extent)."""

    width_sigma: float = 0.08
    height_sigma: float = 0.10
    deform: float = 0.03

    @property
    def off(self) -> bool:
        return self.width_sigma == 0 and self.height_sigma == 0 and self.deform == 0


def augment_shape(shape: Shape, settings: ShapeAugmentation, rng: np.random.Generator, name: str | None = None
                  ) -> Shape:
    """A new instance of ``shape`` (module docstring); draws 2 + 3·9 numbers from ``rng`` whatever the knobs.
    The source's face colours are kept (repaint the result for a new look)."""
    v = np.asarray(shape.vertices, np.float64)
    width, height = rng.standard_normal(2)
    scale = np.exp(np.array([settings.width_sigma * width, 0.0, settings.height_sigma * height]))
    v = v * scale
    for _ in range(3):  # displacement = a·d·sin(2π·f·(u·X) + φ): along d, varying along u
        direction = rng.standard_normal(3)
        along = rng.standard_normal(3)
        frequency, phase = rng.uniform(0.3, 1.0), rng.uniform(0, 2 * np.pi)
        amplitude = settings.deform * rng.uniform(0.5, 1.0)
        direction /= np.linalg.norm(direction)
        along /= np.linalg.norm(along)
        v = v + amplitude * direction[None] * np.sin(2 * np.pi * frequency * (v @ along) + phase)[:, None]
    if settings.off:
        v = np.asarray(shape.vertices, np.float64)
    # keep the length along y: a deformation that made another axis the longest would turn the object frame
    extent = v.max(0) - v.min(0)
    if extent[1] < extent.max():
        v[:, [0, 2]] *= extent[1] / extent.max() * 0.999
    return Shape(name=name or f"{shape.name}_aug", category=shape.category, vertices=normalize_to_object_frame(v),
                 faces=shape.faces, face_colors=shape.face_colors)

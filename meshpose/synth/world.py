"""The synthetic world as one recipe: which shapes a split's images show, how they look, how they are photographed.

A split's instances come from a shape source (procedural shapes of seeds in a range of the split's own, or a
folder of meshes cycled through), each augmented (meshpose.synth.shape_augment) and painted by the category's
appearance model (meshpose.synth.appearance) with draws of its own. Photos come from the photo renderer
(meshpose.synth.photo) or, in the clean world, the flat renderer the emulator uses (meshpose.synth.scene).
``WorldSettings.clean()`` is the first world of this project: the generator's own colours (designed front/back
cues), no augmentation, flat photos.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from meshpose.synth.appearance import paint_shape
from meshpose.synth.photo import OCCLUSION_LEVELS, PhotoSettings, add_occluders, render_photo
from meshpose.synth.scene import SceneCamera, render_scene
from meshpose.synth.shape_augment import ShapeAugmentation, augment_shape
from meshpose.synth.shapes import Shape, make_shape

__all__ = ["WorldSettings", "split_instances", "photograph", "prior_shape", "PRIOR_SEED", "CLUTTER_SEED"]

PRIOR_SEED = 900_001  # procedural seeds of the shapes the emulator's hallucinations draw from
CLUTTER_SEED = 800_001  # procedural seeds of the other objects standing in cluttered photos


@dataclass(frozen=True)
class WorldSettings:
    """looks: 'painted' (the appearance model) or 'generator' (the shape source's own colours); photo:
    'rendered' (the photo renderer) or 'flat' (the emulator's renderer); augmentation: per-instance shape
    augmentation; photo_settings: the photo renderer's knobs; occlusion: NeMo's level 0–3 of the occluders."""

    looks: Literal["painted", "generator"] = "painted"
    photo: Literal["rendered", "flat"] = "rendered"
    augmentation: ShapeAugmentation = field(default_factory=ShapeAugmentation)
    photo_settings: PhotoSettings = field(default_factory=PhotoSettings)
    occlusion: int = 0

    @classmethod
    def clean(cls) -> WorldSettings:
        return cls(looks="generator", photo="flat", augmentation=ShapeAugmentation(0.0, 0.0, 0.0))


def _dress(shape: Shape, category: str, settings: WorldSettings, rng: np.random.Generator, name: str) -> Shape:
    """Augment and paint one instance (draws come from ``rng`` whatever the knobs)."""
    inst = augment_shape(shape, settings.augmentation, rng, name=name)
    colors = paint_shape(inst.vertices, inst.faces, category, rng)
    if settings.looks == "painted":
        inst = Shape(name=name, category=category, vertices=inst.vertices, faces=inst.faces, face_colors=colors)
    return inst


def split_instances(sources: list[Shape], count: int, category: str, settings: WorldSettings,
                    seed: tuple[int, ...]) -> list[Shape]:
    """The ``count`` instances of a split: source ``i % len(sources)``, dressed with the draws of
    ``default_rng([*seed, i])``. With no augmentation and the generator's looks the sources are returned as
    they are (one object per source, shared by the images that cycle through it)."""
    if settings.augmentation.off and settings.looks == "generator":
        return [sources[i % len(sources)] for i in range(count)]
    return [_dress(sources[i % len(sources)], category, settings, np.random.default_rng([*seed, i]),
                   f"{sources[i % len(sources)].name}_{i:04d}") for i in range(count)]


def prior_shape(category: str, key: int, settings: WorldSettings) -> Shape:
    """A procedural instance outside every split (the emulator's prior, the clutter's objects), dressed like
    the world's."""
    return _dress(make_shape(category, PRIOR_SEED + key), category, settings, np.random.default_rng([PRIOR_SEED, key]),
                  f"prior_{key:05d}")


def photograph(shape: Shape, pose, camera: SceneCamera, background: Literal["white", "clutter"],
               rng: np.random.Generator, principal, settings: WorldSettings, others: list[Shape] | None = None):
    """(image (S, S, 3) uint8, mask (S, S) bool, occluded share) of ``shape`` at ``pose`` (a, e, θ) radians."""
    a, e, t = (float(x) for x in pose)
    if settings.photo == "flat":
        image, mask = render_scene(shape, a, e, t, camera, background, rng, principal=principal)
        covered = 0.0
        if settings.occlusion:
            image, covered = add_occluders(image, mask, OCCLUSION_LEVELS[settings.occlusion], rng)
        return image, mask, covered
    image, mask, info = render_photo(shape, a, e, t, camera, background, rng, principal, settings.photo_settings,
                                     OCCLUSION_LEVELS[settings.occlusion], others)
    return image, mask, info["occluded"]

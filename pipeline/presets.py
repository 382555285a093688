"""Run sizes: overrides deep-merged over the stage Configs' defaults, ``{section: {key: value}}``.

- ``smoke``: seconds on a laptop CPU, in the clean world (below), big enough to learn something; used by the
  tests and CI (their accuracy tests state the level it reaches).
- ``default``: the README run (minutes on a CPU), in the hard world (meshpose.synth.world: painted, augmented
  shapes, rendered photos, the emulator's failure modes).
- ``clean``: the project's first, easy world at the default sizes of its time (12 instances × 84 views): the
  generator's own colours, no shape augmentation, photos from the emulator's flat renderer, an emulator without
  tilt, drift or hallucination (and the merge as the default had it until 2026-12-22: 2 fine-tune epochs, no hull
  alignment).
- ``paper``: the paper's sizes (84 views, 512 px, ResNet-50, 150 instances); meant for a GPU.

Keys must exist in the section's Config (``pipeline run --preset NAME`` fails at start otherwise, listing the
valid keys). A section left empty keeps the Config's defaults. Nested Config fields are nested dicts.
"""

from __future__ import annotations

from typing import Any

# The project's first world: the generator's own colours, no shape augmentation, flat photos, an emulator with pose
# noise, rare flips and mild appearance defects only (no orbit tilt, drift or hallucination).
CLEAN_WORLD: dict[str, dict[str, Any]] = {
    "prepare": {"looks": "generator", "photo": "flat", "shape_width_sigma": 0.0, "shape_height_sigma": 0.0,
                "shape_deform": 0.0},
    "generate": {"janus_p": 0.05, "orbit_tilt_sigma_deg": 0.0, "scale_drift": 0.0, "centre_drift": 0.0,
                 "hallucination_p": 0.0, "drift_growth": 0.0, "detail_loss": 0.0},
}

PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    "smoke": {
        "prepare": {"num_train": 4, "num_test": 16, "image_size": 128, **CLEAN_WORLD["prepare"]},
        "generate": {"num_views": 24, "image_size": 64, **CLEAN_WORLD["generate"]},
        "superres": {"scale": 1},
        # a short budget wants a high rate: at 4 epochs lr 2e-3 reaches Acc30 0.81 (upper bound) where 5e-4
        # reaches 0.63 and NeMo's 1e-4 stays near chance (tests/test_science.py)
        "train": {"encoder": "resnet_tiny", "d": 32, "epochs": 4, "image_size": 64, "batch_size": 8,
                  "icosphere_subdivisions": 2, "lr": 2e-3},
        "merge": {"num_rotations": 500, "finetune_epochs": 1},
        "evaluate": {"azimuth_step_deg": 30.0, "elevation_deg": [-30.0, 60.0, 30.0], "theta_deg": [-30.0, 30.0, 30.0],
                     "refine_steps": 5, "overlays": 1},
    },
    "default": {
        # twice the paper-grid instances with half their views (24 × 42 = the same 1,008 training views as 12 × 84):
        # the paper's own ablations gain more from instances than from views (its Tables 3 and 4); chosen on the
        # 120-photo validation split, 5 seeds: 0.779 -> 0.831 (4 seeds of 5 up), test 0.776 -> 0.804 (BENCHMARKS.md,
        # "more instances, fewer views each")
        "prepare": {"num_train": 24},
        "generate": {"image_size": 128, "num_views": 42},
        "superres": {"scale": 1},
        # 6 CPU epochs: Adam at 5e-4 (not NeMo's 1e-4) converges in that budget (BENCHMARKS.md: acc30 0.90 → 1.00)
        # a quarter of the views' paint darkened (train.paint_darken): chosen on a 120-photo validation split, 5 seeds
        # (0.709 -> 0.779; BENCHMARKS.md, "dark paint from light paint"), test 0.714 -> 0.776
        # a quarter of the views over a procedural texture (train.background_aug): the generated views are all on
        # white, so without it cluttered photos fail (validation 0.087); chosen on the 120-photo validation split,
        # 3 seeds: cluttered 0.087 -> 0.398, white level (0.828 -> 0.817, within the seeds' spread); test white
        # 0.791 -> 0.804, cluttered 0.101 -> 0.376 (BENCHMARKS.md, "background augmentation for cluttered photos")
        "train": {"encoder": "resnet_tiny", "epochs": 6, "image_size": 128, "lr": 5e-4, "paint_darken": 0.25,
                  "background_aug": 0.25},
        # the hulls' front/back and registration make the category frame consistent, and only then does a longer
        # fine-tune pay (BENCHMARKS.md, "the merge's front/back decided by shape": validation 0.352 → 0.442 at 6
        # epochs, test 0.300 → 0.393, 3 seeds; 6 fine-tune epochs without the hulls gain nothing); 10 epochs chosen
        # on validation (0.442 → 0.495), test 0.393 → 0.409 ("a gate on the hulls' front/back")
        "merge": {"finetune_epochs": 10, "hull_alignment": "register"},
        # a photo segment rejects (clutter) gets its mask from the model's own foreground head, so the silhouette
        # term runs on it too: chosen on the 120-photo cluttered validation split, 3 seeds: 0.398 -> 0.487 (every
        # seed up); white photos, which segment masks, are untouched (BENCHMARKS.md, "masks from the model itself")
        "evaluate": {"feature_masks": True},
    },
    "clean": {
        "prepare": dict(CLEAN_WORLD["prepare"]),
        "generate": {"image_size": 128, **CLEAN_WORLD["generate"]},
        "superres": {"scale": 1},
        "train": {"encoder": "resnet_tiny", "epochs": 6, "image_size": 128, "lr": 5e-4},
        "merge": {"finetune_epochs": 2},
    },
    "paper": {
        "prepare": {"num_train": 150, "num_test": 200, "image_size": 512},
        "generate": {"num_views": 84, "image_size": 256},
        "superres": {"scale": 2},
        "train": {"encoder": "resnet50", "d": 128, "image_size": 512, "epochs": 20, "batch_size": 16},
        "merge": {"finetune_epochs": 5, "num_rotations": 20000},
        "evaluate": {"azimuth_step_deg": 5.0},
    },
}

DEFAULT_PRESET = "default"

"""Pictures of the synthetic world for docs/: photos (clean world against the hard world, clutter, NeMo's
occlusion levels), the same instances as CAD meshes, and an emulated view set with its failure modes labelled.

    python benchmarks/world_pictures.py docs/ [--cad ../shared/cad/pascal3d/car]

Writes world_photos.png and world_views.png (and world_cad.png with --cad) into the folder.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from meshpose.geometry.views import paper_view_grid_deg
from meshpose.synth import SceneCamera, load_mesh_folder, make_shape
from meshpose.synth.emulator import EmulatorNoise, emulate_views
from meshpose.synth.world import WorldSettings, photograph, prior_shape, split_instances
from pipeline.inspection import contact_sheet


def _save(sheet: np.ndarray, path: Path) -> None:
    from PIL import Image

    Image.fromarray(sheet).save(path, format="PNG")
    print(path)


def photos(out: Path) -> None:
    camera = SceneCamera(image_size=256, focal_px=480.0, distance=3.0, principal_jitter=0.0)
    centre = np.array([128.0, 128.0])
    source = [make_shape("car", 3)]
    clean, hard = WorldSettings.clean(), WorldSettings()
    images, labels = [], []
    for i, pose in enumerate([(40, 15, 0), (160, 25, 5), (250, 10, -5), (320, 30, 0)]):
        pose = np.radians(pose)
        a, _, _ = photograph(source[0], pose, camera, "white", np.random.default_rng(i), centre, clean)
        inst = split_instances(source, 4, "car", hard, (0, 0))[i]
        b, _, _ = photograph(inst, pose, camera, "white", np.random.default_rng(i), centre, hard)
        images += [a, b]
        labels += [f"clean world, az {np.degrees(pose[0]):.0f}", f"hard world, az {np.degrees(pose[0]):.0f}"]
    others = [prior_shape("car", k, hard) for k in range(3)]
    inst = split_instances(source, 8, "car", hard, (0, 1))
    for level in (0, 1, 2, 3):
        world = WorldSettings(occlusion=level)
        img, _, covered = photograph(inst[4 + level], np.radians([70 + 40 * level, 20, 0]), camera, "clutter",
                                     np.random.default_rng(10 + level), centre, world, others)
        images.append(img)
        labels.append(f"clutter, occlusion L{level}" + (f" ({100 * covered:.0f} %)" if level else ""))
    _save(contact_sheet(np.stack(images), labels, cols=4, thumb=192), out / "world_photos.png")


def cad(out: Path, folder: Path) -> None:
    camera = SceneCamera(image_size=256, focal_px=480.0, distance=3.0, principal_jitter=0.0)
    sources = load_mesh_folder(folder)
    hard = WorldSettings()
    inst = split_instances(sources, 8, sources[0].category, hard, (0, 0))
    images = [photograph(s, np.radians([30 + 45 * i, 20, 0]), camera, "white", np.random.default_rng(i),
                         np.array([128.0, 128.0]), hard)[0] for i, s in enumerate(inst)]
    labels = [f"{s.name.rsplit('_', 1)[0]}: augmented, painted" for s in inst]
    _save(contact_sheet(np.stack(images), labels, cols=4, thumb=192), out / "world_cad.png")


def views(out: Path) -> None:
    shape = split_instances([make_shape("car", 3)], 1, "car", WorldSettings(), (0, 0))[0]
    noise = EmulatorNoise(janus_p=0.15, orbit_tilt_sigma_deg=10.0, scale_drift=0.05, centre_drift=0.02,
                          hallucination_p=0.3, drift_growth=1.0, detail_loss=0.5)
    grid = paper_view_grid_deg(84)
    # the whole orbit at two of the grid's elevations, so the far side's failure modes show
    deltas = np.concatenate([np.sort(grid[grid[:, 1] == el], axis=0) for el in (0.0, 30.0)])
    v = emulate_views(shape, np.radians([40, 15, 0]), deltas, 128, 230.0, 3.0, noise, np.random.default_rng(4),
                      prior=prior_shape("car", 1, WorldSettings()))
    labels = [f"Δaz {d[0]:+.0f} Δel {d[1]:+.0f}" + (" flip" if j else "") + (" halluc." if h else "")
              for d, j, h in zip(deltas, v.janus, v.hallucinated, strict=True)]
    print(f"orbit tilt of this view set: {v.orbit_tilt_deg:.1f}°")
    _save(contact_sheet(v.images, labels, cols=12, thumb=112), out / "world_views.png")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--cad", type=Path, default=None)
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    photos(args.out)
    views(args.out)
    if args.cad is not None:
        cad(args.out, args.cad)


if __name__ == "__main__":
    main()

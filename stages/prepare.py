"""Stage `prepare`: the unannotated input images, and their ground truth kept apart.

Source `synthetic` (meshpose.synth.world): each training image shows a distinct instance — a procedural shape or
a mesh-folder shape, augmented and painted by the category's appearance model — photographed at a random pose by
the photo renderer (specular light, ground shadow, white or cluttered background, sensor noise, JPEG). The
evaluation images are made the same way from *other* shapes: the test split's (``test_shapes``) or, with
``eval_split = validation``, the validation split's (``validation_shapes``), on which settings are chosen before
the test split reports them. Poses go to ``hidden/gt_poses.parquet``, shapes and cameras to ``hidden/`` as well:
only the generate emulator, upper_bound and evaluate read them.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, ClassVar, Literal

import cv2
import numpy as np
from pydantic import Field, field_validator

from meshpose.geometry.pose import pascal_pose_to_rotmat
from schemas.manifest import StageManifest
from schemas.npz import write_npz
from schemas.parquet import write_rows
from schemas.prepare import SHAPE_NPZ, GtPoseRow, HiddenInstanceRow, ImageRow
from stages.base import BaseConfig, ConfigError, StageConfig, StageResult, Workspace, finish_stage

STAGE = "prepare"


class Config(StageConfig):
    SECTION: ClassVar[str] = STAGE
    source: Literal["synthetic", "pascal3d", "kitti", "folder"] = Field(
        "synthetic", description="where the images come from")
    root: str | None = Field(None, description="data root for pascal3d / kitti / folder sources")
    split: str = Field("train", description="pascal3d/kitti split to read as the training images")
    train_shapes: str = Field("procedural", description="'procedural', a folder of meshes (.off/.obj/.ply/.glb) or "
                                                       "a comma-separated list of mesh files and folders")
    test_shapes: str = Field("procedural", description="'procedural' or a folder of meshes; never the train ones")
    validation_shapes: str = Field("procedural", description="'procedural' or a folder of meshes for the "
                                                            "validation split; never the train or test ones")
    eval_split: Literal["test", "validation"] = Field(
        "test", description="which held-out split the evaluation images come from: choose settings on "
                            "'validation', report them on 'test'")
    looks: Literal["painted", "generator"] = Field(
        "painted", description="'painted': the category's appearance model on every shape (real paint colours, "
                               "parts from the geometry); 'generator': the source's own colours (the clean world)")
    photo: Literal["rendered", "flat"] = Field(
        "rendered", description="'rendered': the photo renderer (Blinn-Phong, shadow, noise, JPEG); 'flat': the "
                                "emulator's flat renderer (the clean world)")
    shape_width_sigma: float = Field(0.08, ge=0, description="shape augmentation: std of the log width/length "
                                                             "ratio per instance (estimate: real cars ±8 %)")
    shape_height_sigma: float = Field(0.10, ge=0, description="shape augmentation: std of the log height/length "
                                                              "ratio per instance (estimate: real cars ±10 %)")
    shape_deform: float = Field(0.03, ge=0, description="shape augmentation: amplitude of each of three smooth "
                                                        "deformation waves, unit extent (estimate)")
    test_occlusion: int = Field(0, ge=0, le=3, description="occluders on the evaluation photos: NeMo's level "
                                                           "L1–L3 (20–40 / 40–60 / 60–80 % of the object); 0 = none")
    num_train: int = Field(12, ge=1, description="unannotated training images (one instance each if procedural)")
    num_test: int = Field(40, ge=0, description="held-out test images (eval_split 'test')")
    num_validation: int = Field(
        120, ge=0, description="held-out validation images (eval_split 'validation'): three times the test split, "
                               "since 40 photos per seed could not tell a +0.07 lever from noise (BENCHMARKS.md, "
                               "'dark paint from light paint'); evaluation is cheap beside training")
    image_size: int = Field(256, ge=32, description="rendered photo side, pixels")
    focal_px: float = Field(480.0, gt=0, description="photo camera focal length, pixels (at image_size 256)")
    distance: float = Field(3.0, gt=0, description="photo camera distance, object units")
    azimuth_deg: tuple[float, float] = Field((0.0, 360.0), description="uniform range of training azimuths")
    elevation_deg: tuple[float, float] = Field((-10.0, 40.0), description="uniform range of elevations")
    theta_deg: tuple[float, float] = Field((-10.0, 10.0), description="uniform range of in-plane rotations")
    test_elevation_deg: tuple[float, float] = Field((0.0, 30.0), description="elevation range of test images")
    test_theta_deg: tuple[float, float] = Field((-10.0, 10.0), description="theta range of test images")
    background: Literal["white", "clutter"] = Field("white", description="training photo background")
    test_background: Literal["white", "clutter"] = Field("white", description="test photo background")
    max_faces: int = Field(2000, ge=100, description="mesh-folder shapes are decimated to this many faces")
    decimation: Literal["cluster", "quadric"] = Field(
        "cluster", description="how mesh-folder shapes are decimated: 'cluster' (vertex clustering; keeps CAD "
                               "soups' silhouettes best, BENCHMARKS.md) or 'quadric' (trimesh + "
                               "fast-simplification; clusters when it cannot reach max_faces)")
    kitti_min_box_px: float = Field(40.0, ge=0, description="kitti: minimum 2-D box height, pixels (0 keeps all)")
    kitti_max_truncation: float = Field(0.15, ge=0, le=1, description="kitti: maximum truncation (1 keeps all)")
    kitti_max_occlusion: int = Field(0, ge=0, le=3, description="kitti: maximum occlusion level (3 keeps all)")
    kitti_split_file: str | None = Field(None, description="kitti: split file ('<frame> train|test' lines or JSON); "
                                                           "None hashes frame ids, about 25 % to test")
    box_csv: str | None = Field(None, description="folder: CSV file,x0,y0,x1,y1 with one box per image")
    include_coarse: bool = Field(False, description="pascal3d: keep test objects with only coarse angles")

    @field_validator("azimuth_deg", "elevation_deg", "theta_deg", "test_elevation_deg", "test_theta_deg")
    @classmethod
    def _ordered(cls, v, info):
        if v[0] > v[1]:
            raise ValueError(f"range {v} must be (low, high)")
        if "elevation" in info.field_name and max(abs(v[0]), abs(v[1])) > 90:
            raise ValueError(f"range {v}: elevations lie within ±90°")
        return v

    @property
    def num_evaluation(self) -> int:
        """The evaluation images prepare makes: ``num_validation`` on the validation split, else ``num_test``."""
        return self.num_validation if self.eval_split == "validation" else self.num_test


def run(params: dict[str, Any], ws: Workspace, shard: str | None = None) -> StageManifest:
    started = time.time()
    base, cfg = BaseConfig.from_params(params), Config.from_params(params)
    if cfg.source != "synthetic":
        from stages.prepare_datasets import run_dataset_source

        result = run_dataset_source(cfg, base, ws)
    else:
        result = _run_synthetic(cfg, base, ws)
    return finish_stage(ws, STAGE, {"base": base.model_dump(), STAGE: cfg.model_dump()}, result, started)


def _sources(spec: str, category: str, count: int, seed: int, max_faces: int, key: str,
             decimation: str = "cluster"):
    """A split's source shapes: procedural ones of seeds ``seed + i``, or the meshes of a folder, or of a
    comma-separated list of mesh files and folders (e.g. some of a category's CAD models)."""
    from meshpose.synth import load_mesh_folder, make_shape

    if spec == "procedural":
        return [make_shape(category, seed=seed + i) for i in range(count)]
    shapes = []
    for part in (p.strip() for p in spec.split(",") if p.strip()):
        path = Path(part).expanduser()
        if not path.exists():
            raise ConfigError(f"prepare.{key} = {spec!r}: {path} is neither a folder of meshes nor a mesh file")
        shapes += load_mesh_folder(path, category=category, max_faces=max_faces, decimation=decimation)
    return shapes


def _mesh_files(spec: str) -> list[str]:
    """The mesh files a shape spec names (folders expanded), resolved."""
    from meshpose.synth import MESH_SUFFIXES

    out = []
    for part in (p.strip() for p in spec.split(",") if p.strip()):
        path = Path(part).expanduser().resolve()
        out += [str(f) for f in sorted(path.iterdir()) if f.suffix.lower() in MESH_SUFFIXES] if path.is_dir() \
            else [str(path)]
    return out


def world_settings(cfg: Config, occlusion: int = 0):
    from meshpose.synth.shape_augment import ShapeAugmentation
    from meshpose.synth.world import WorldSettings

    return WorldSettings(looks=cfg.looks, photo=cfg.photo,
                         augmentation=ShapeAugmentation(cfg.shape_width_sigma, cfg.shape_height_sigma,
                                                        cfg.shape_deform), occlusion=occlusion)


# (split, seed offset of its procedural shapes, rng stream): the three splits never share a shape
SPLITS = {"train": (1, 0), "test": (50_001, 1), "validation": (70_001, 2)}


def _run_synthetic(cfg: Config, base: BaseConfig, ws: Workspace) -> StageResult:
    from meshpose.synth import SceneCamera, sample_principal
    from meshpose.synth.world import CLUTTER_SEED, photograph, prior_shape, split_instances

    out, hidden = ws.stage_dir(STAGE), ws.hidden_dir(STAGE)
    (out / "images").mkdir(parents=True, exist_ok=True)
    (hidden / "shapes").mkdir(parents=True, exist_ok=True)
    for stale in (hidden / "shapes").glob("*.npz"):
        stale.unlink()
    camera = SceneCamera(image_size=cfg.image_size, focal_px=cfg.focal_px * cfg.image_size / 256.0,
                         distance=cfg.distance)
    evaluation = cfg.eval_split
    folders = {"train": cfg.train_shapes, "test": cfg.test_shapes, "validation": cfg.validation_shapes}
    used = [mesh for f in folders.values() if f != "procedural" for mesh in _mesh_files(f)]
    if len(used) != len(set(used)):
        raise ConfigError("prepare.train_shapes, test_shapes and validation_shapes name the same mesh or folder: "
                          "held-out shapes must be held out")
    images, gts, instances = [], [], []
    counts: dict[str, int] = {}
    for split, n, el_range, th_range, bg in (
            ("train", cfg.num_train, cfg.elevation_deg, cfg.theta_deg, cfg.background),
            (evaluation, cfg.num_evaluation, cfg.test_elevation_deg, cfg.test_theta_deg, cfg.test_background)):
        offset, stream = SPLITS[split]
        world = world_settings(cfg, cfg.test_occlusion if split != "train" else 0)
        sources = _sources(folders[split], base.category, max(n, 1), base.seed * 100_003 + offset, cfg.max_faces,
                           f"{split}_shapes", cfg.decimation)
        shapes = split_instances(sources, n, base.category, world, (base.seed, stream))
        others = [prior_shape(base.category, CLUTTER_SEED + k, world) for k in range(3)] if bg == "clutter" else []
        distinct = len({id(s) for s in shapes})
        counts[f"{split}_shapes"] = distinct
        rng = np.random.default_rng([base.seed, stream])
        table_split = "train" if split == "train" else "test"
        occluded = []
        for i in range(n):
            shape = shapes[i]
            shape_id = f"{split}_shape_{i if distinct == n else i % len(sources):04d}"
            image_id = f"{table_split}_{i:05d}"
            pose = np.radians([rng.uniform(*cfg.azimuth_deg), rng.uniform(*el_range), rng.uniform(*th_range)])
            principal = sample_principal(camera, rng)
            image, mask, covered = photograph(shape, pose, camera, bg, rng, principal, world, others)
            occluded.append(covered)
            path = out / "images" / f"{image_id}.png"
            _write_png(path, image)
            images.append(ImageRow(image_id=image_id, split=table_split, path=ws.relative(path),
                                   width=image.shape[1], height=image.shape[0], category=base.category,
                                   source="synthetic", box=_mask_box(mask) if table_split == "test" else None))
            a, e, t = (float(x) for x in pose)
            gts.append(GtPoseRow(image_id=image_id, azimuth_deg=float(np.degrees(a)), elevation_deg=float(
                np.degrees(e)), theta_deg=float(np.degrees(t)), distance=cfg.distance,
                rotation=pascal_pose_to_rotmat(a, e, t).ravel().tolist()))
            instances.append(HiddenInstanceRow(image_id=image_id, shape_id=shape_id, focal_px=camera.focal_px,
                                               principal_u=float(principal[0]), principal_v=float(principal[1]),
                                               occluded=covered))
            shape_path = hidden / "shapes" / f"{shape_id}.npz"
            if not shape_path.exists():
                write_npz(shape_path, {"vertices": shape.vertices, "faces": shape.faces,
                                       "face_colors": shape.face_colors}, SHAPE_NPZ)
        if split != "train" and occluded and world.occlusion:
            counts["occluded_percent_mean"] = int(round(100 * float(np.mean(occluded))))
    result = StageResult()
    result.outputs += [out / "images.parquet", hidden / "gt_poses.parquet", hidden / "instances.parquet"]
    write_rows(out / "images.parquet", images, ImageRow)
    write_rows(hidden / "gt_poses.parquet", gts, GtPoseRow)
    write_rows(hidden / "instances.parquet", instances, HiddenInstanceRow)
    result.counts = {"train_images": cfg.num_train, "test_images": cfg.num_evaluation,
                     "evaluation_split_is_validation": int(evaluation == "validation"), **counts}
    return result


def _mask_box(mask: np.ndarray) -> list[float] | None:
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return None
    return [float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1)]


def _write_png(path: Path, image: np.ndarray) -> None:
    from schemas.io import atomic_path

    ok, data = cv2.imencode(".png", cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError(f"could not encode {path}")
    with atomic_path(path) as tmp:
        tmp.write_bytes(data.tobytes())

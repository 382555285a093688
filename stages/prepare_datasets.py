"""Real-data sources of stage `prepare`: PASCAL3D+, KITTI and a folder of the user's images.

Every source writes the same artifacts as the synthetic one, so the downstream stages read them uniformly:

- ``artifacts/prepare/images/<image_id>.png`` and ``images.parquet`` (:class:`ImageRow`). PASCAL3D+ and KITTI:
  one row per object, the written image is a 256×256 object-centred crop (the box's longer side ≈ 200 px, white
  outside the photo) and ``box`` is the object's box in that crop; PASCAL3D+ Image_sets ``train`` → split
  'train', ``val`` → 'test'; KITTI from the split file (or a stable hash of the frame id). Folder: one row per
  image, the image as read (EXIF applied, RGB, huge ones shrunk, ``downscale`` recorded), all 'train'.
- ``hidden/gt_poses.parquet`` (:class:`GtPoseRow`, PASCAL3D+ rotation) for every PASCAL3D+/KITTI object with a
  pose (coarse PASCAL3D+ annotations flagged ``coarse``); an empty table for a folder. No ``hidden/shapes`` and
  no ``hidden/instances.parquet`` for real data (stale ones of an earlier synthetic run are removed).
- Every unreadable image or unusable annotation is recorded in ``rejected`` with its reason; the run goes on.

Parameters beyond the prepare Config's ``source``, ``root``, ``split`` are read with ``getattr`` and the
defaults of :data:`DEFAULTS`, so this module works before they are declared in ``stages.prepare.Config``.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from meshpose.imageio import ImageReadError, read_image_rgb
from schemas.manifest import Rejected
from schemas.parquet import write_rows
from schemas.prepare import GtPoseRow, ImageRow
from stages.base import BaseConfig, ConfigError, StageResult, Workspace, require_usable

STAGE = "prepare"

DEFAULTS: dict[str, Any] = {
    "kitti_min_box_px": 40.0,  # KITTI 'easy': 2-D box height ≥ 40 px
    "kitti_max_truncation": 0.15,
    "kitti_max_occlusion": 0,
    "kitti_split_file": None,
    "box_csv": None,
    "include_coarse": False,
}
KITTI_TEST_FRACTION = 0.25  # frames hashed to 'test' when no split file is given (681 / (2047 + 681) ≈ 0.25)


def param(cfg, name: str):
    return getattr(cfg, name, DEFAULTS[name])


def run_dataset_source(cfg, base: BaseConfig, ws: Workspace) -> StageResult:
    """Prepare ``cfg.source`` in ('pascal3d', 'kitti', 'folder') from ``cfg.root``."""
    if cfg.source not in ("pascal3d", "kitti", "folder"):
        raise ConfigError(f"prepare.source = {cfg.source!r}: not a dataset source (pascal3d, kitti, folder)")
    if not cfg.root:
        raise ConfigError(f"prepare.root is not set: source '{cfg.source}' reads its data from a folder")
    root = Path(cfg.root).expanduser()
    if not root.is_dir():
        raise ConfigError(f"prepare.root = {cfg.root!r}: not a folder")
    if cfg.source in ("pascal3d", "kitti") and cfg.split != "train":
        raise ConfigError(f"prepare.split = {cfg.split!r}: for source '{cfg.source}' only 'train' is supported "
                          "(the official train split feeds the pipeline, the official test/val split is held out)")
    writer = _Writer(ws, cfg.source, base.category)
    if cfg.source == "pascal3d":
        _pascal3d(cfg, base, root, writer)
    elif cfg.source == "kitti":
        _kitti(cfg, base, root, writer)
    else:
        _folder(cfg, root, writer)
    return writer.finish()


# ------------------------------------------------------------------------------------------------- writer
class _Writer:
    def __init__(self, ws: Workspace, source: str, category: str):
        self.ws, self.source, self.category = ws, source, category
        self.out, self.hidden = ws.stage_dir(STAGE), ws.hidden_dir(STAGE)
        self.images: list[ImageRow] = []
        self.gts: list[GtPoseRow] = []
        self.rejected: list[Rejected] = []
        self.counts: dict[str, int] = {}
        self._ids: set[str] = set()
        self._clear_stale()

    def _clear_stale(self) -> None:
        """Files an earlier run of this stage (another source) left that would now be wrong."""
        for p in (self.out / "images").glob("*.png"):
            p.unlink()
        for p in (self.hidden / "shapes").glob("*.npz"):
            p.unlink()
        (self.hidden / "instances.parquet").unlink(missing_ok=True)
        (self.out / "images").mkdir(parents=True, exist_ok=True)
        self.hidden.mkdir(parents=True, exist_ok=True)

    def count(self, key: str, n: int = 1) -> None:
        self.counts[key] = self.counts.get(key, 0) + n

    def unique_id(self, raw: str) -> str:
        from meshpose.datasets.folder import sanitise_id

        base = sanitise_id(raw)
        candidate, n = base, 1
        while candidate in self._ids:
            n += 1
            candidate = f"{base}_{n}"
        self._ids.add(candidate)
        return candidate

    def path_text(self, path: Path | None) -> str | None:
        if path is None:
            return None
        try:
            return self.ws.relative(path)
        except ValueError:  # the data set lives outside the workspace
            return str(Path(path).resolve())

    def reject(self, item_id: str, reason: str, path: Path | None = None) -> None:
        self.rejected.append(Rejected(item_id=item_id, reason=reason, path=self.path_text(path)))

    def add_image(self, image_id: str, split: str, image: np.ndarray, box: list[float] | None,
                  downscale: float = 1.0) -> None:
        from schemas.io import atomic_path

        path = self.out / "images" / f"{image_id}.png"
        ok, data = cv2.imencode(".png", cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2BGR))
        if not ok:
            raise RuntimeError(f"could not encode {path}")
        with atomic_path(path) as tmp:
            tmp.write_bytes(data.tobytes())
        self.images.append(ImageRow(image_id=image_id, split=split, path=self.ws.relative(path),
                                    width=int(image.shape[1]), height=int(image.shape[0]), category=self.category,
                                    source=self.source, box=[float(c) for c in box] if box is not None else None,
                                    downscale=float(downscale)))
        self.count(f"{split}_images")

    def add_gt(self, image_id: str, azimuth: float, elevation: float, theta: float, distance: float,
               rotation: np.ndarray, coarse: bool = False) -> None:
        """Angles in radians (stored in degrees, azimuth in [0, 360))."""
        azimuth_deg = float(np.degrees(azimuth)) % 360.0
        azimuth_deg = 0.0 if azimuth_deg >= 360.0 else azimuth_deg
        self.gts.append(GtPoseRow(image_id=image_id, azimuth_deg=azimuth_deg,
                                  elevation_deg=float(np.degrees(elevation)), theta_deg=float(np.degrees(theta)),
                                  distance=float(distance), rotation=np.asarray(rotation, float).ravel().tolist(),
                                  coarse=bool(coarse)))

    def finish(self) -> StageResult:
        result = StageResult(rejected=self.rejected)
        train = sum(r.split == "train" for r in self.images)
        require_usable(STAGE, train, f"training images from source '{self.source}'", self.rejected)
        write_rows(self.out / "images.parquet", self.images, ImageRow)
        write_rows(self.hidden / "gt_poses.parquet", self.gts, GtPoseRow)
        result.outputs += [self.out / "images.parquet", self.hidden / "gt_poses.parquet"]
        self.counts.setdefault("train_images", train)
        self.counts.setdefault("test_images", 0)
        self.counts["gt_poses"] = len(self.gts)
        self.counts["rejected"] = len(self.rejected)
        result.counts = dict(sorted(self.counts.items()))
        return result


def _find_image(folder: Path, stem: str, filename: str | None, extensions) -> Path | None:
    if filename and (folder / filename).is_file():
        return folder / filename
    for ext in extensions:
        if (folder / f"{stem}{ext}").is_file():
            return folder / f"{stem}{ext}"
    return None


def _require_dir(path: Path, what: str) -> None:
    if not path.is_dir():
        raise ConfigError(f"prepare.root: {path} is missing ({what})")


# ----------------------------------------------------------------------------------------------- pascal3d
def _pascal3d(cfg, base: BaseConfig, root: Path, w: _Writer) -> None:
    from meshpose.datasets.pascal3d import (
        CROP_SIZE,
        IMAGE_EXTENSIONS,
        Pascal3DError,
        crop_square,
        load_record,
        object_rotation,
        read_image_set,
        square_crop_transform,
    )

    cls, db = base.category, "imagenet"
    for sub in ("Images", "Annotations", "Image_sets"):
        _require_dir(root / sub, "a PASCAL3D+ root has Images/, Annotations/, Image_sets/ (and CAD/)")
    try:
        train, test = read_image_set(root, cls, "train", db), read_image_set(root, cls, "val", db)
    except FileNotFoundError as exc:
        raise ConfigError(f"prepare.root (pascal3d, category '{cls}'): {exc}") from None
    test_set = set(test)
    overlap = [s for s in train if s in test_set]
    if overlap:
        w.count("train_val_overlap", len(overlap))  # held out: they stay test images only
    include_coarse = bool(param(cfg, "include_coarse"))
    images_dir, ann_dir = root / "Images" / f"{cls}_{db}", root / "Annotations" / f"{cls}_{db}"
    for split, stems in (("train", [s for s in train if s not in test_set]), ("test", test)):
        for stem in stems:
            mat = ann_dir / f"{stem}.mat"
            if not mat.is_file():
                w.reject(stem, "annotation file missing", mat)
                continue
            try:
                record = load_record(mat)
            except Pascal3DError as exc:
                w.reject(stem, str(exc).removeprefix(f"{mat}: "), mat)
                continue
            objects = [o for o in record.objects if o.cls == cls]
            w.count("objects", len(objects))
            if not objects:
                w.count("images_without_object")
                continue
            ids = [w.unique_id(f"{stem}_{o.index}") for o in objects]
            image_path = _find_image(images_dir, stem, record.filename, IMAGE_EXTENSIONS)
            if image_path is None:
                for oid in ids:
                    w.reject(oid, "image file missing", images_dir / f"{stem}.JPEG")
                continue
            try:
                loaded = read_image_rgb(image_path)
            except ImageReadError as exc:
                for oid in ids:
                    w.reject(oid, exc.reason, image_path)
                continue
            s = loaded.downscale
            for oid, obj in zip(ids, objects, strict=True):
                if not obj.has_pose:
                    w.reject(oid, "no viewpoint annotation", mat)
                    continue
                if obj.box is None:
                    w.reject(oid, "no valid bbox", mat)
                    continue
                w.add_gt(oid, math.radians(obj.azimuth_deg), math.radians(obj.elevation_deg),
                         math.radians(obj.theta_deg), obj.distance, object_rotation(obj), coarse=obj.coarse)
                if obj.coarse:
                    w.count("coarse")
                    if split == "test" and not include_coarse:
                        w.count("coarse_test_left_out")  # its GT row stays (coarse = true), no test image
                        continue
                box = [c * s for c in obj.box]
                centre = None  # the object's origin projects to the principal point: centre the crop there
                if not obj.coarse and obj.principal is not None:
                    u, v = obj.principal[0] * s, obj.principal[1] * s
                    if box[0] <= u <= box[2] and box[1] <= v <= box[3]:
                        centre = (u, v)
                transform = square_crop_transform(box, centre, CROP_SIZE)
                crop = crop_square(loaded.image, transform, CROP_SIZE)
                (bx0, by0), (bx1, by1) = transform.apply([box[:2], box[2:]])
                crop_box = [float(np.clip(c, 0, CROP_SIZE)) for c in (bx0, by0, bx1, by1)]
                w.add_image(oid, split, crop, crop_box)


# -------------------------------------------------------------------------------------------------- kitti
def _kitti(cfg, base: BaseConfig, root: Path, w: _Writer) -> None:
    from meshpose.datasets.kitti import (
        KittiError,
        KittiLabel,
        hashed_split,
        keep_label,
        kitti_pose,
        read_calib_p2,
        read_label_file,
        read_split_file,
        virtual_crop,
    )
    from meshpose.datasets.pascal3d import CROP_SIZE

    if base.category.lower() != "car":
        raise ConfigError(f"base.category = {base.category!r}: the kitti source provides cars only (category 'car')")
    data = root / "training" if (root / "training").is_dir() else root
    for sub in ("image_2", "label_2", "calib"):
        _require_dir(data / sub, "a KITTI object root has training/image_2, training/label_2, training/calib")
    split_map = None
    split_file = param(cfg, "kitti_split_file")
    if split_file:
        path = Path(split_file).expanduser()
        if not path.is_absolute() and not path.is_file() and (root / path).is_file():
            path = root / path
        if not path.is_file():
            raise ConfigError(f"prepare.kitti_split_file = {split_file!r}: file not found")
        try:
            split_map = read_split_file(path)
        except KittiError as exc:
            raise ConfigError(f"prepare.kitti_split_file: {exc}") from None
    filters = (float(param(cfg, "kitti_min_box_px")), float(param(cfg, "kitti_max_truncation")),
               int(param(cfg, "kitti_max_occlusion")))
    for label_path in sorted((data / "label_2").glob("*.txt")):
        frame = label_path.stem
        chosen: list[tuple[str, str, KittiLabel]] = []
        for k, label in enumerate(read_label_file(label_path)):
            raw_id = f"{frame}_{k}"
            if isinstance(label, KittiError):
                w.reject(raw_id, str(label), label_path)
                continue
            if label.type != "Car":
                continue
            w.count("objects")
            if split_map is not None:
                split = split_map.get(raw_id, split_map.get(frame))
                if split is None:
                    w.count("not_in_split_file")
                    continue
            else:
                split = hashed_split(frame, KITTI_TEST_FRACTION)
            if keep_label(label, *filters) is not None:
                w.count("filtered_out")
                continue
            chosen.append((w.unique_id(raw_id), split, label))
        if not chosen:
            continue
        calib = data / "calib" / f"{frame}.txt"
        try:
            P2 = read_calib_p2(calib)
        except (OSError, KittiError) as exc:
            reason = "calib file missing" if not calib.is_file() else str(exc).removeprefix(f"{calib}: ")
            for oid, _, _ in chosen:
                w.reject(oid, reason, calib)
            continue
        image_path = _find_image(data / "image_2", frame, None, (".png", ".PNG", ".jpg", ".jpeg"))
        if image_path is None:
            for oid, _, _ in chosen:
                w.reject(oid, "image file missing", data / "image_2" / f"{frame}.png")
            continue
        try:
            loaded = read_image_rgb(image_path)
        except ImageReadError as exc:
            for oid, _, _ in chosen:
                w.reject(oid, exc.reason, image_path)
            continue
        for oid, split, label in chosen:
            try:
                pose = kitti_pose(label, P2)
                crop, box, _ = virtual_crop(loaded.image, label, P2, pose, CROP_SIZE, downscale=loaded.downscale)
            except KittiError as exc:
                w.reject(oid, str(exc), label_path)
                continue
            w.add_gt(oid, pose.azimuth, pose.elevation, pose.theta, pose.distance, pose.rotation)
            w.add_image(oid, split, crop, box)


# ------------------------------------------------------------------------------------------------- folder
def _folder(cfg, root: Path, w: _Writer) -> None:
    from meshpose.datasets.folder import FolderError, assign_ids, list_images, read_box_csv, scale_and_clip_box

    boxes: dict[str, list[float]] = {}
    csv_name = param(cfg, "box_csv")
    csv_path = None
    if csv_name:
        csv_path = Path(csv_name).expanduser()
        if not csv_path.is_absolute() and not csv_path.is_file() and (root / csv_path).is_file():
            csv_path = root / csv_path
        if not csv_path.is_file():
            raise ConfigError(f"prepare.box_csv = {csv_name!r}: file not found")
        try:
            boxes = read_box_csv(csv_path)
        except FolderError as exc:
            raise ConfigError(f"prepare.box_csv: {exc}") from None
    paths = list_images(root)
    names = {p.name for p in paths}
    for name in sorted(set(boxes) - names):
        w.reject(name, "box_csv names a file that is not an image in the folder", csv_path)
    ids = assign_ids(paths)
    for p in paths:
        image_id = ids[p]
        try:
            loaded = read_image_rgb(p)
        except ImageReadError as exc:
            w.reject(image_id, exc.reason, p)
            continue
        box = None
        if p.name in boxes:
            h, wd = loaded.image.shape[:2]
            box = scale_and_clip_box(boxes[p.name], loaded.downscale, wd, h)
            if box is None:
                w.reject(image_id, f"box {boxes[p.name]} lies outside the image", p)
                continue
            w.count("boxes")
        w.add_image(image_id, "train", loaded.image, box, downscale=loaded.downscale)

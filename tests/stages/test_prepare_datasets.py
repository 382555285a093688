"""Stage `prepare` on real-data sources: PASCAL3D+ and KITTI trees in their real formats, a folder of images."""

import importlib.util
import json
import math
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
from PIL import Image

from meshpose.geometry.pose import pascal_pose_to_rotmat
from schemas.parquet import read_rows
from schemas.prepare import GtPoseRow, ImageRow
from stages.base import BaseConfig, ConfigError, Workspace
from stages.prepare_datasets import run_dataset_source

_spec = importlib.util.spec_from_file_location(
    "dataset_fixtures", Path(__file__).parents[1] / "meshpose" / "datasets" / "dataset_fixtures.py")
fx = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(fx)


def cfg(source, root, **extra):
    return SimpleNamespace(source=source, root=str(root), split="train", **extra)


def tables(ws):
    images = {r.image_id: r for r in read_rows(ws.stage_dir("prepare") / "images.parquet", ImageRow)}
    gts = {r.image_id: r for r in read_rows(ws.hidden_dir("prepare") / "gt_poses.parquet", GtPoseRow)}
    return images, gts


def read_png(ws, row):
    return cv2.cvtColor(cv2.imread(str(ws.resolve(row.path))), cv2.COLOR_BGR2RGB)


@pytest.fixture(scope="module")
def pascal_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("pascal3d")
    return root, fx.build_pascal3d(root)


@pytest.fixture(scope="module")
def kitti_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("kitti")
    fx.build_kitti(root)
    return root


# ----------------------------------------------------------------------------------------------- pascal3d
def test_pascal3d_rows_crops_gt_and_rejections(pascal_root, tmp_path):
    root, expected = pascal_root
    ws = Workspace(tmp_path)
    stale = [ws.stage_dir("prepare") / "images" / "train_00000.png", ws.hidden_dir("prepare") / "instances.parquet",
             ws.hidden_dir("prepare") / "shapes" / "train_shape_0000.npz"]
    for p in stale:  # left by an earlier synthetic run
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(b"old")
    result = run_dataset_source(cfg("pascal3d", root), BaseConfig(category="car"), ws)
    assert not any(p.exists() for p in stale)
    images, gts = tables(ws)
    # the person and the bottle are ignored; the coarse val car is left out of the test images by default
    assert {k: r.split for k, r in images.items()} == {"img_a_0": "train", "img_a_2": "train", "img_b_0": "test"}
    assert set(gts) == {"img_a_0", "img_a_2", "img_b_0", "img_c_0"}
    for image_id, row in images.items():
        assert (row.width, row.height, row.source, row.category) == (256, 256, "pascal3d", "car")
        x0, y0, x1, y1 = row.box
        assert 0 <= x0 < x1 <= 256 and 0 <= y0 < y1 <= 256
        if not expected[image_id]["coarse"]:  # the crop is centred on the object's origin (the red dot)
            assert max(x1 - x0, y1 - y0) == pytest.approx(200.0, abs=0.5)
            np.testing.assert_allclose(read_png(ws, row)[127:129, 127:129].mean((0, 1)), fx.RED, atol=40)
    for image_id, g in gts.items():
        exp = expected[image_id]
        assert (g.azimuth_deg, g.elevation_deg, g.theta_deg, g.distance, g.coarse) == pytest.approx(
            (exp["azimuth"], exp["elevation"], exp["theta"], exp["distance"], exp["coarse"]))
        np.testing.assert_allclose(np.reshape(g.rotation, (3, 3)), pascal_pose_to_rotmat(
            *np.radians([exp["azimuth"], exp["elevation"], exp["theta"]])), atol=1e-12)
    reasons = {r.item_id: r.reason for r in result.rejected}
    assert set(reasons) == {"img_broken_0", "img_nomat"}
    assert "corrupt" in reasons["img_broken_0"] or "not an image" in reasons["img_broken_0"]
    assert reasons["img_nomat"] == "annotation file missing"
    assert result.counts["train_images"] == 2 and result.counts["test_images"] == 1
    assert result.counts["coarse"] == 2 and result.counts["coarse_test_left_out"] == 1


def test_pascal3d_include_coarse_and_stage_run(pascal_root, tmp_path):
    root, _ = pascal_root
    ws = Workspace(tmp_path / "a")
    run_dataset_source(cfg("pascal3d", root, include_coarse=True), BaseConfig(category="car"), ws)
    images, gts = tables(ws)
    assert images["img_c_0"].split == "test" and gts["img_c_0"].coarse
    # through the stage entry point (only the Config fields that exist today)
    from stages.prepare import run

    ws = Workspace(tmp_path / "b")
    manifest = run({"base": {"category": "car"}, "prepare": {"source": "pascal3d", "root": str(root)}}, ws)
    assert manifest.counts["test_images"] == 1
    assert {r.item_id for r in manifest.rejected} == {"img_broken_0", "img_nomat"}
    on_disk = json.loads((ws.stage_dir("prepare") / "manifest.json").read_text())
    assert "artifacts/prepare/hidden/gt_poses.parquet" in on_disk["outputs"]


# -------------------------------------------------------------------------------------------------- kitti
def test_kitti_default_filters_and_rejections(kitti_root, tmp_path):
    ws = Workspace(tmp_path)
    split = tmp_path / "split.txt"  # frame-level keys: every car of a frame goes to that split
    split.write_text("000001 train\n000002 train\n000003 test\n000004 test\n")
    result = run_dataset_source(cfg("kitti", kitti_root, kitti_split_file=str(split)), BaseConfig(category="car"),
                                ws)
    images, gts = tables(ws)
    # rows 0 and 3 pass 'easy' (height ≥ 40 px, truncation ≤ 0.15, occlusion 0); row 4 is far and occluded,
    # row 5 truncated; the Pedestrian and DontCare rows are not cars
    assert set(images) == {"000001_0", "000001_3"} == set(gts)
    assert result.counts["filtered_out"] == 2
    reasons = {r.item_id: r.reason for r in result.rejected}
    assert set(reasons) == {"000002_0", "000003_0"}
    assert reasons["000003_0"] == "calib file missing"
    for row in images.values():
        assert row.source == "kitti" and row.split == "train" and row.box is not None
        np.testing.assert_allclose(read_png(ws, row)[127:129, 127:129].mean((0, 1)), fx.RED, atol=60)
    # row 0: straight ahead of camera 2 (x = −0.06 in camera 0), front along +z (ry = −1.57): the rear view
    g = gts["000001_0"]
    assert g.azimuth_deg == pytest.approx(180.0, abs=0.1) and g.theta_deg == 0.0 and not g.coarse
    assert g.elevation_deg == pytest.approx(math.degrees(math.atan2(1.65 - 0.75, 12.0)), abs=0.05)  # camera above
    assert g.distance == pytest.approx(math.hypot(0.9, 12.0) / 4.0, rel=1e-3)  # car length = 1 object unit
    np.testing.assert_allclose(np.reshape(g.rotation, (3, 3)), pascal_pose_to_rotmat(
        math.radians(g.azimuth_deg), math.radians(g.elevation_deg), 0.0), atol=1e-9)
    # row 3: azimuth = alpha + 270° (mod 360), alpha as written in the label
    alpha = float((kitti_root / "training" / "label_2" / "000001.txt").read_text().splitlines()[3].split()[3])
    diff = (gts["000001_3"].azimuth_deg - math.degrees(alpha) - 270.0) % 360
    assert min(diff, 360 - diff) < 0.6  # label rounding, and camera 2 is 6 cm beside camera 0


def test_kitti_permissive_filters_and_split_file(kitti_root, tmp_path):
    split = tmp_path / "split.txt"
    split.write_text("000001_0 train\n000001_3 test\n000001_4 train\n000001_5 test\n000002 train\n")
    ws = Workspace(tmp_path / "ws")
    result = run_dataset_source(cfg("kitti", kitti_root, kitti_min_box_px=0, kitti_max_truncation=1.0,
                                    kitti_max_occlusion=3, kitti_split_file=str(split)),
                                BaseConfig(category="car"), ws)
    images, _ = tables(ws)
    assert {k: r.split for k, r in images.items()} == {"000001_0": "train", "000001_3": "test",
                                                       "000001_4": "train", "000001_5": "test"}
    assert result.counts["not_in_split_file"] == 1  # 000003 is not listed
    assert {r.item_id for r in result.rejected} == {"000002_0"}


# ------------------------------------------------------------------------------------------------- folder
def make_folder(root: Path) -> None:
    root.mkdir()
    rgb = np.zeros((30, 40, 3), np.uint8)
    rgb[:, :20] = (255, 0, 0)  # left half red in the stored pixels
    exif = Image.Exif()
    exif[0x0112] = 6  # displayed rotated 90° clockwise: 30 wide, 40 high, red on top
    Image.fromarray(rgb).save(root / "car one.jpg", exif=exif, quality=95)
    rgba = np.zeros((50, 60, 4), np.uint8)
    rgba[10:40, 10:50] = (0, 0, 255, 255)  # transparent elsewhere → white
    Image.fromarray(rgba, "RGBA").save(root / "car.png")
    Image.fromarray(np.full((32, 48, 3), 128, np.uint8)).save(root / "car.webp")
    Image.fromarray(np.full((60, 5000, 3), 200, np.uint8)).save(root / "wide.png")
    (root / "broken.jpg").write_bytes(b"\xff\xd8\xff not a jpeg")
    Image.fromarray(np.zeros((8, 8, 3), np.uint8)).save(root / "tiny.png")
    (root / "readme.txt").write_text("not an image")
    (root / "boxes.csv").write_text("file,x0,y0,x1,y1\ncar one.jpg,2,3,28,38\nwide.png,100,10,5100,50\n"
                                    "gone.jpg,1,1,5,5\ncar.webp,100,100,200,200\n")


def test_folder_rows_and_rejections(tmp_path):
    root = tmp_path / "photos"
    make_folder(root)
    ws = Workspace(tmp_path / "ws")
    result = run_dataset_source(cfg("folder", root, box_csv="boxes.csv"), BaseConfig(category="car"), ws)
    images, gts = tables(ws)
    assert gts == {}  # no ground truth for the user's images
    assert set(images) == {"car_one", "car", "wide"}
    assert all(r.split == "train" and r.source == "folder" for r in images.values())
    one = images["car_one"]
    assert (one.width, one.height, one.box, one.downscale) == (30, 40, [2.0, 3.0, 28.0, 38.0], 1.0)
    pixels = read_png(ws, one)
    assert pixels[2, 15, 0] > 200 and pixels[37, 15, 0] < 60  # EXIF applied: red on top
    png = read_png(ws, images["car"])
    assert png[0, 0].tolist() == [255, 255, 255] and png[20, 20].tolist() == [0, 0, 255]
    wide = images["wide"]
    s = 4096 / 5000
    assert wide.downscale == pytest.approx(s) and wide.width == 4096
    np.testing.assert_allclose(wide.box, [100 * s, 10 * s, 4096.0, 50 * s])  # scaled, clipped to the image
    assert images["car"].box is None
    reasons = {r.item_id: r.reason for r in result.rejected}
    assert set(reasons) == {"broken", "tiny", "gone.jpg", "car_2"}
    assert "too small" in reasons["tiny"] and "outside" in reasons["car_2"]
    assert result.counts["train_images"] == 3 and result.counts["boxes"] == 2


# -------------------------------------------------------------------------------------------- config errors
def test_config_errors(tmp_path, kitti_root, pascal_root):
    base = BaseConfig(category="car")
    ws = Workspace(tmp_path)
    with pytest.raises(ConfigError, match="not a folder"):
        run_dataset_source(cfg("folder", tmp_path / "nope"), base, ws)
    with pytest.raises(ConfigError, match="root is not set"):
        run_dataset_source(SimpleNamespace(source="kitti", root=None, split="train"), base, ws)
    with pytest.raises(ConfigError, match="cars only"):
        run_dataset_source(cfg("kitti", kitti_root), BaseConfig(category="bus"), ws)
    with pytest.raises(ConfigError, match="split"):
        run_dataset_source(SimpleNamespace(source="pascal3d", root=str(pascal_root[0]), split="val"), base, ws)
    with pytest.raises(ConfigError, match="image set"):
        run_dataset_source(cfg("pascal3d", pascal_root[0]), BaseConfig(category="bus"), ws)
    with pytest.raises(ConfigError, match="Image_sets"):
        run_dataset_source(cfg("pascal3d", kitti_root), base, ws)
    with pytest.raises(ConfigError, match="kitti_split_file"):
        run_dataset_source(cfg("kitti", kitti_root, kitti_split_file="missing.txt"), base, ws)
    (tmp_path / "empty").mkdir()
    with pytest.raises(ConfigError, match="box_csv"):
        run_dataset_source(cfg("folder", tmp_path / "empty", box_csv="boxes.csv"), base, ws)
    with pytest.raises(RuntimeError, match="no usable training images"):
        run_dataset_source(cfg("folder", tmp_path / "empty"), base, ws)

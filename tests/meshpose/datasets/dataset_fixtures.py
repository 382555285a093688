"""Tiny PASCAL3D+ and KITTI trees in the real on-disk formats, plus the independent reference formulas.

Used by the dataset tests here and by tests/stages/test_prepare_datasets.py (loaded by file path)."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import scipy.io as sio

# ---------------------------------------------------------------------------------------------- PASCAL3D+
RED, GREEN, BLUE = (255, 0, 0), (0, 255, 0), (0, 0, 255)  # RGB


def project_3d_m(x3d, azimuth_deg, elevation_deg, theta_deg, distance, focal, viewport, px, py):
    """PASCAL3D+ project_3d.m, literally (angles in degrees as in the record). Returns MATLAB pixel
    coordinates (1-based: pixel k has its centre at k)."""
    a = azimuth_deg * math.pi / 180
    e = elevation_deg * math.pi / 180
    d = distance
    f = focal
    theta = theta_deg * math.pi / 180
    principal = np.array([px, py])
    # camera center
    C = np.zeros(3)
    C[0] = d * math.cos(e) * math.sin(a)
    C[1] = -d * math.cos(e) * math.cos(a)
    C[2] = d * math.sin(e)
    # Rotate coordinate system by theta is equal to rotating the model by -theta.
    a = -a
    e = -(math.pi / 2 - e)
    # rotation matrix
    Rz = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
    Rx = np.array([[1, 0, 0], [0, math.cos(e), -math.sin(e)], [0, math.sin(e), math.cos(e)]])
    R = Rx @ Rz
    # perspective project matrix
    M = viewport
    P = np.array([[M * f, 0, 0], [0, M * f, 0], [0, 0, -1]]) @ np.hstack([R, -R @ C[:, None]])
    # project
    x = P @ np.hstack([x3d, np.ones((len(x3d), 1))]).T
    x[0] = x[0] / x[2]
    x[1] = x[1] / x[2]
    x = x[:2]
    # rotation matrix 2D
    R2d = np.array([[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]])
    x = (R2d @ x).T
    # transform to image coordinates
    x[:, 1] = -1 * x[:, 1]
    return x + principal


def _viewpoint(azimuth, elevation, theta, distance, px, py, az_coarse, el_coarse, focal=1.0, viewport=2000.0):
    return {"azimuth": float(azimuth), "elevation": float(elevation), "theta": float(theta),
            "distance": float(distance), "focal": float(focal), "px": float(px), "py": float(py),
            "viewport": float(viewport), "azimuth_coarse": float(az_coarse), "elevation_coarse": float(el_coarse),
            "error": 0.0, "interval_azimuth": 0.0, "interval_elevation": 0.0, "num_anchor": 10.0}


def _object(cls, bbox, viewpoint, truncated=0, occluded=0, difficult=0, cad_index=1):
    return {"class": cls, "view": "Frontal", "bbox": np.array(bbox, dtype=np.float64), "bndbox": {
        "xmin": float(bbox[0]), "ymin": float(bbox[1]), "xmax": float(bbox[2]), "ymax": float(bbox[3])},
        "orglabel": 1.0, "truncated": float(truncated), "occluded": float(occluded), "difficult": float(difficult),
        "viewpoint": viewpoint if viewpoint is not None else np.zeros((0, 0)), "cad_index": float(cad_index),
        "anchors": np.zeros((0, 0))}


def _struct_array(objects: list[dict]) -> np.ndarray:
    """A 1×N MATLAB struct array (what PASCAL3D+ record.objects is)."""
    names = list(objects[0])
    arr = np.empty((1, len(objects)), dtype=[(n, "O") for n in names])
    for k, obj in enumerate(objects):
        arr[0, k] = tuple(obj[n] for n in names)
    return arr


def _record(filename, width, height, objects):
    return {"folder": "car_imagenet", "filename": filename, "source": {"database": "ImageNet"},
            "size": {"width": float(width), "height": float(height), "depth": 3.0}, "segmented": 0.0,
            "imgsize": np.array([width, height, 3], dtype=np.float64), "database": "ImageNet", "objects": objects}


def _dot(image, u_matlab, v_matlab, rgb, radius=4):
    """A filled disc centred on MATLAB pixel (u, v) (1-based) of an RGB image."""
    cv2.circle(image, (int(round(u_matlab - 1)), int(round(v_matlab - 1))), radius, rgb, -1)


def _write_jpeg(path: Path, rgb: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 98])


def build_pascal3d(root: Path) -> dict:
    """A PASCAL3D+ tree for class car: Images/, Annotations/ (.mat record), Image_sets/, CAD/.

    train list: img_a (fine car + a person + a coarse car, struct array of 3), img_broken (unreadable JPEG),
    img_nomat (no annotation file), img_nocar (only a bottle). val list: img_b (one fine car: a single struct),
    img_c (one coarse car). Each fine car has a red dot at its principal point (px, py)."""
    root = Path(root)
    img_dir, ann_dir = root / "Images" / "car_imagenet", root / "Annotations" / "car_imagenet"
    ann_dir.mkdir(parents=True)
    (root / "Image_sets").mkdir()
    (root / "CAD" / "car").mkdir(parents=True)
    (root / "CAD" / "car" / "01.off").write_text("OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")
    expected = {}

    # img_a: 320×240, a fine car, a person (viewpoint []), a coarse car (distance 0)
    image = np.full((240, 320, 3), 90, np.uint8)
    fine_a = _viewpoint(30.0, 10.0, 5.0, 5.5, 150.0, 105.0, 30.0, 15.0)
    coarse_a = _viewpoint(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 120.0, 20.0)
    _dot(image, 150.0, 105.0, RED)
    objects = [_object("car", [61, 41, 260, 180], fine_a, truncated=1),
               _object("person", [10, 10, 40, 100], None),
               _object("car", [220, 30, 319, 120], coarse_a, occluded=1)]
    _write_jpeg(img_dir / "img_a.JPEG", image)
    sio.savemat(ann_dir / "img_a.mat", {"record": _record("img_a.JPEG", 320, 240, _struct_array(objects))})
    expected["img_a_0"] = dict(split="train", azimuth=30.0, elevation=10.0, theta=5.0, distance=5.5, coarse=False,
                               bbox=[61, 41, 260, 180], px=150.0, py=105.0, viewport=2000.0, focal=1.0)
    expected["img_a_2"] = dict(split="train", azimuth=120.0, elevation=20.0, theta=0.0, distance=0.0, coarse=True,
                               bbox=[220, 30, 319, 120])

    # img_b: a single object (record.objects is one struct, not an array)
    image = np.full((300, 400, 3), 60, np.uint8)
    fine_b = _viewpoint(200.0, 25.0, -10.0, 7.0, 210.0, 160.0, 195.0, 30.0, viewport=3000.0)
    _dot(image, 210.0, 160.0, RED)
    _write_jpeg(img_dir / "img_b.JPEG", image)
    sio.savemat(ann_dir / "img_b.mat", {"record": _record("img_b.JPEG", 400, 300,
                                                          _object("car", [100, 80, 330, 250], fine_b))})
    expected["img_b_0"] = dict(split="test", azimuth=200.0, elevation=25.0, theta=-10.0, distance=7.0, coarse=False,
                               bbox=[100, 80, 330, 250], px=210.0, py=160.0, viewport=3000.0, focal=1.0)

    # img_c: one coarse car in the val list
    image = np.full((200, 200, 3), 120, np.uint8)
    _write_jpeg(img_dir / "img_c.JPEG", image)
    sio.savemat(ann_dir / "img_c.mat", {"record": _record("img_c.JPEG", 200, 200, _struct_array([
        _object("car", [20, 20, 180, 150], _viewpoint(0, 0, 0, 0, 0, 0, 300.0, -5.0))]))})
    expected["img_c_0"] = dict(split="test", azimuth=300.0, elevation=-5.0, theta=0.0, distance=0.0, coarse=True,
                               bbox=[20, 20, 180, 150])

    # unreadable image, missing annotation, an image without cars
    (img_dir / "img_broken.JPEG").write_bytes(b"\xff\xd8\xff\xe0 this is not really a jpeg")
    sio.savemat(ann_dir / "img_broken.mat", {"record": _record("img_broken.JPEG", 100, 100, _struct_array([
        _object("car", [1, 1, 50, 50], _viewpoint(10, 10, 0, 4, 25, 25, 10, 10))]))})
    _write_jpeg(img_dir / "img_nomat.JPEG", np.zeros((50, 50, 3), np.uint8))
    _write_jpeg(img_dir / "img_nocar.JPEG", np.zeros((50, 50, 3), np.uint8))
    sio.savemat(ann_dir / "img_nocar.mat", {"record": _record("img_nocar.JPEG", 50, 50, _struct_array([
        _object("bottle", [1, 1, 20, 40], None)]))})

    (root / "Image_sets" / "car_imagenet_train.txt").write_text("img_a\nimg_broken\nimg_nomat\nimg_nocar\n")
    (root / "Image_sets" / "car_imagenet_val.txt").write_text("img_b\nimg_c\n")
    return expected


# --------------------------------------------------------------------------------------------------- KITTI
# A real KITTI P2 (training frame 000000): camera 2 sits 6 cm to the left of the rectified camera 0.
P2_REAL = np.array([[721.5377, 0.0, 609.5593, 44.85728], [0.0, 721.5377, 172.854, 0.2163791],
                    [0.0, 0.0, 1.0, 0.002745884]])
DONTCARE = "DontCare -1 -1 -10 503.89 169.71 590.61 190.13 -1 -1 -1 -1000 -1000 -1000 -10"
PEDESTRIAN = "Pedestrian 0.00 0 -0.20 712.40 143.00 810.73 307.92 1.89 0.48 1.20 1.84 1.47 8.41 0.01"


def kitti_corners(dims_hwl, location, rotation_y) -> np.ndarray:
    """(8, 3) box corners in camera-0 coordinates, as the devkit's computeBox3D.m. Corners 0, 1, 4, 5 are the
    front face (local x = +l/2), corners 4..7 the top face (local y = −h)."""
    h, w, l = dims_hwl
    c, s = math.cos(rotation_y), math.sin(rotation_y)
    R = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    x = [l / 2, l / 2, -l / 2, -l / 2, l / 2, l / 2, -l / 2, -l / 2]
    y = [0, 0, 0, 0, -h, -h, -h, -h]
    z = [w / 2, -w / 2, -w / 2, w / 2, w / 2, -w / 2, -w / 2, w / 2]
    return (R @ np.array([x, y, z])).T + np.asarray(location, dtype=np.float64)


def project_p2(P2, points) -> np.ndarray:
    """KITTI image coordinates (pixel centres at integers) of camera-0 points (N, 3)."""
    x = (P2 @ np.hstack([points, np.ones((len(points), 1))]).T).T
    return x[:, :2] / x[:, 2:]


def kitti_alpha(location, rotation_y) -> float:
    a = rotation_y - math.atan2(location[0], location[2])
    return (a + math.pi) % (2 * math.pi) - math.pi


def label_line(kind, dims, location, ry, P2, truncated=0.0, occluded=0) -> str:
    """A 15-column label line whose 2-D box is the projected 3-D box (clipped to a 1242×375 image)."""
    uv = project_p2(P2, kitti_corners(dims, location, ry))
    x0, y0 = np.clip(uv.min(0), 0, [1241, 374])
    x1, y1 = np.clip(uv.max(0), 0, [1241, 374])
    values = [truncated, occluded, kitti_alpha(location, ry), x0, y0, x1, y1, *dims, *location, ry]
    return kind + " " + " ".join(f"{v:.2f}" if i != 1 else str(int(v)) for i, v in enumerate(values))


def write_calib(path: Path, P2: np.ndarray) -> None:
    eye = " ".join(f"{v:.12e}" for v in np.hstack([np.eye(3), np.zeros((3, 1))]).ravel())
    lines = [f"P0: {eye}", f"P1: {eye}", "P2: " + " ".join(f"{v:.12e}" for v in P2.ravel()), f"P3: {eye}",
             "R0_rect: " + " ".join(f"{v:.12e}" for v in np.eye(3).ravel()),
             f"Tr_velo_to_cam: {eye}", f"Tr_imu_to_velo: {eye}"]
    path.write_text("\n".join(lines) + "\n")


CARS_000001 = [  # (label row, dims (h, w, l), location, rotation_y, truncated, occluded)
    (0, (1.50, 1.60, 4.00), (-0.06, 1.65, 12.0), -math.pi / 2, 0.0, 0),  # straight ahead, seen from behind
    (3, (1.45, 1.70, 4.20), (4.00, 1.70, 20.0), 0.30, 0.0, 0),  # right of the road
    (4, (1.50, 1.60, 3.90), (-8.0, 1.80, 60.0), 1.20, 0.0, 2),  # far and occluded: filtered by the defaults
    (5, (1.50, 1.60, 4.10), (-5.0, 1.70, 9.0), 2.50, 0.50, 0),  # truncated: filtered by the defaults
]


def build_kitti(root: Path) -> dict:
    """A KITTI object tree: training/{image_2, label_2, calib}.

    000001: four cars (see CARS_000001), a Pedestrian and a DontCare row; the image has a red dot where each
    car's 3-D box centre projects and a green dot at each box corner. 000002: one car, unreadable image.
    000003: one car, no calib file. 000004: only a DontCare row."""
    data = Path(root) / "training"
    for sub in ("image_2", "label_2", "calib"):
        (data / sub).mkdir(parents=True)
    image = np.full((375, 1242, 3), 100, np.uint8)
    lines = {}
    for row, dims, loc, ry, trunc, occ in CARS_000001:
        lines[row] = label_line("Car", dims, loc, ry, P2_REAL, trunc, occ)
        corners = kitti_corners(dims, loc, ry)
        for u, v in project_p2(P2_REAL, corners):
            cv2.circle(image, (int(round(u)), int(round(v))), 3, GREEN, -1)
        centre = np.array(loc) - [0, dims[0] / 2, 0]
        (u, v), = project_p2(P2_REAL, centre[None])
        cv2.circle(image, (int(round(u)), int(round(v))), 3, RED, -1)
    lines[1], lines[2] = PEDESTRIAN, DONTCARE
    (data / "label_2" / "000001.txt").write_text("\n".join(lines[k] for k in range(6)) + "\n")
    cv2.imwrite(str(data / "image_2" / "000001.png"), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    write_calib(data / "calib" / "000001.txt", P2_REAL)

    car = label_line("Car", (1.5, 1.6, 4.0), (1.0, 1.6, 15.0), 0.0, P2_REAL)
    (data / "label_2" / "000002.txt").write_text(car + "\n")
    (data / "image_2" / "000002.png").write_bytes(b"\x89PNG\r\n\x1a\n truncated")
    write_calib(data / "calib" / "000002.txt", P2_REAL)
    (data / "label_2" / "000003.txt").write_text(car + "\n")
    cv2.imwrite(str(data / "image_2" / "000003.png"), np.zeros((375, 1242, 3), np.uint8))
    (data / "label_2" / "000004.txt").write_text(DONTCARE + "\n")
    cv2.imwrite(str(data / "image_2" / "000004.png"), np.zeros((375, 1242, 3), np.uint8))
    write_calib(data / "calib" / "000004.txt", P2_REAL)
    return {"cars": CARS_000001}

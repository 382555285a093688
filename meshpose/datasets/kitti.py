"""KITTI 3-D object labels → PASCAL3D+-style poses of a virtual camera looking at each car.

Layout of a KITTI object root::

    training/image_2/<frame>.png
    training/label_2/<frame>.txt   15 columns: type truncated occluded alpha x1 y1 x2 y2 h w l x y z rotation_y
                                   (a 16th, score, only in result files)
    training/calib/<frame>.txt     'P2: 12 floats' (3×4, rectified camera 0 → image of camera 2)

KITTI camera frame: x right, y down, z forward. A label's ``location`` is the bottom centre of the 3-D box in
rectified camera-0 coordinates; its local frame has x along the car's length (forward), y down, z along its
width, turned by ``rotation_y`` about the camera's y axis: ``X_cam = R_y(ry)·X_local + location`` with
``R_y(φ) = [[cos φ, 0, sin φ], [0, 1, 0], [−sin φ, 0, cos φ]]`` (the devkit's box corners).

The project's object frame (z up, length along y, front towards −y) maps to the KITTI local frame by
``X_local = M·X_obj``, ``M = [[0, −1, 0], [0, 0, −1], [1, 0, 0]]`` (front −y_obj → +x_local, up +z_obj → −y_local,
x_obj → +z_local, a proper rotation).

The virtual camera sits at camera 2's centre, looks at the 3-D box centre ``c = location − (0, h/2, 0)``, and keeps
the car's up axis upright (θ = 0). Its pose: the direction from the box centre to the camera, expressed in the
object frame, gives (azimuth, elevation) with ``C = d·(cos e·sin a, −cos e·cos a, sin e)``. So the azimuth is the
physical heading relative to the viewing ray, ``a = alpha + 3π/2 (mod 2π)`` with KITTI's
``alpha = ry − atan2(x, z)``, and the elevation is positive when the camera is above the car (the box centre
below the optical centre, y > 0 in KITTI). NeMo's CreateKITTI3D flips that sign; we do not.
Distances are in object units: the car's longest box side is 1 (as the PASCAL3D+ CAD models).

The crop is rendered exactly for that virtual camera (a homography of the photo, the camera only rotates), so
the box centre lands at the crop centre and the GT pose holds for a centred camera.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from meshpose.geometry.pose import pascal_pose_to_rotmat

__all__ = ["KittiLabel", "KittiPose", "KittiError", "parse_label_line", "read_label_file", "read_calib_p2",
           "keep_label", "box_centre", "kitti_pose", "virtual_crop", "read_split_file", "hashed_split",
           "OBJECT_TO_LOCAL", "rot_y_kitti"]

OBJECT_TO_LOCAL = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])  # X_local = M · X_obj
KITTI_TO_PASCAL_CAMERA = np.diag([1.0, -1.0, -1.0])  # KITTI camera (y down, looks +z) → ours (y up, looks −z)


class KittiError(ValueError):
    """A label, calibration or split file cannot be used; the message says why."""


@dataclass(frozen=True)
class KittiLabel:
    type: str
    truncated: float
    occluded: int
    alpha: float
    box: tuple[float, float, float, float]  # (left, top, right, bottom) as in the file (pixel indices)
    dimensions: tuple[float, float, float]  # (h, w, l) metres
    location: tuple[float, float, float]  # bottom centre, rectified camera-0 frame, metres
    rotation_y: float
    score: float | None = None

    @property
    def edge_box(self) -> tuple[float, float, float, float]:
        """The 2-D box in the project's pixel-edge convention: pixels left..right inclusive → [left, right + 1]."""
        x0, y0, x1, y1 = self.box
        return (x0, y0, x1 + 1.0, y1 + 1.0)


@dataclass(frozen=True)
class KittiPose:
    azimuth: float  # radians in [0, 2π)
    elevation: float  # radians
    theta: float  # 0: the virtual camera keeps the car upright
    distance: float  # object units (longest box side = 1)
    distance_m: float
    rotation: np.ndarray  # (3, 3) object → our virtual camera (PASCAL3D+ convention) = pascal_pose_to_rotmat(a, e, 0)
    look: np.ndarray  # (3, 3) rows: virtual camera axes (x right, y down, z forward) in camera-2 coordinates
    centre_cam2: np.ndarray  # (3,) box centre in camera-2 coordinates, metres


def rot_y_kitti(phi: float) -> np.ndarray:
    c, s = math.cos(phi), math.sin(phi)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


# ------------------------------------------------------------------------------------------------- parsing
def parse_label_line(line: str) -> KittiLabel:
    parts = line.split()
    if len(parts) not in (15, 16):
        raise KittiError(f"a label line has 15 columns (16 with a score), got {len(parts)}: {line.strip()!r}")
    try:
        v = [float(x) for x in parts[1:]]
    except ValueError:
        raise KittiError(f"non-numeric value in label line {line.strip()!r}") from None
    return KittiLabel(type=parts[0], truncated=v[0], occluded=int(round(v[1])), alpha=v[2],
                      box=(v[3], v[4], v[5], v[6]), dimensions=(v[7], v[8], v[9]), location=(v[10], v[11], v[12]),
                      rotation_y=v[13], score=v[14] if len(v) == 15 else None)


def read_label_file(path: str | Path) -> list[KittiLabel | KittiError]:
    """Every non-blank line of a label file, in order: a :class:`KittiLabel`, or the error for a bad line
    (kept in place so row indices stay the file's)."""
    rows: list[KittiLabel | KittiError] = []
    for line in Path(path).read_text().splitlines():
        if not line.strip():
            continue
        try:
            rows.append(parse_label_line(line))
        except KittiError as exc:
            rows.append(exc)
    return rows


def read_calib_p2(path: str | Path) -> np.ndarray:
    """(3, 4) float64 P2 from a KITTI calib file (``P2: p00 p01 … p23``)."""
    path = Path(path)
    for line in path.read_text().splitlines():
        key, _, rest = line.partition(":")
        if key.strip() == "P2":
            try:
                values = [float(x) for x in rest.split()]
            except ValueError:
                raise KittiError(f"{path}: non-numeric P2") from None
            if len(values) != 12:
                raise KittiError(f"{path}: P2 has {len(values)} values, expected 12")
            P2 = np.array(values, dtype=np.float64).reshape(3, 4)
            if not (P2[0, 0] > 0 and P2[1, 1] > 0 and abs(P2[2, 2] - 1.0) < 1e-6):
                raise KittiError(f"{path}: P2 is not a rectified camera matrix ({values})")
            return P2
    raise KittiError(f"{path}: no 'P2:' line")


def keep_label(label: KittiLabel, min_box_px: float = 0.0, max_truncation: float = 1.0,
               max_occlusion: int = 3) -> str | None:
    """None if the label passes the filters, else why not. ``min_box_px`` is on the 2-D box height (KITTI's
    difficulty criterion); with (0, 1, 3) every row passes."""
    height = label.box[3] - label.box[1]
    if height < min_box_px:
        return f"box height {height:.1f} px < {min_box_px}"
    if label.truncated > max_truncation:
        return f"truncation {label.truncated:.2f} > {max_truncation}"
    if label.occluded > max_occlusion:
        return f"occlusion {label.occluded} > {max_occlusion}"
    return None


# ---------------------------------------------------------------------------------------------------- pose
def box_centre(label: KittiLabel) -> np.ndarray:
    """3-D box centre, rectified camera-0 frame: location − (0, h/2, 0) (y points down)."""
    h = label.dimensions[0]
    x, y, z = label.location
    return np.array([x, y - h / 2.0, z], dtype=np.float64)


def _camera2_offset(P2: np.ndarray) -> np.ndarray:
    """t with X_cam2 = X_cam0 + t (P2 = K·[I | t])."""
    return np.linalg.solve(P2[:, :3], P2[:, 3])


def kitti_pose(label: KittiLabel, P2: np.ndarray) -> KittiPose:
    """The pose of the virtual camera looking at the box centre (module docstring)."""
    h, w, l = label.dimensions
    if not (h > 0 and w > 0 and l > 0):
        raise KittiError(f"non-positive box dimensions {label.dimensions}")
    centre = box_centre(label) + _camera2_offset(P2)
    dist_m = float(np.linalg.norm(centre))
    if not (centre[2] > 0 and dist_m > 0):
        raise KittiError(f"box centre {centre.round(3).tolist()} is not in front of the camera")
    # direction from the box centre to the camera, in the KITTI local frame, then in the object frame
    to_camera_local = rot_y_kitti(label.rotation_y).T @ (-centre)
    d = OBJECT_TO_LOCAL.T @ to_camera_local / dist_m
    elevation = math.asin(max(-1.0, min(1.0, float(d[2]))))
    azimuth = math.atan2(float(d[0]), float(-d[1])) % (2 * math.pi)
    azimuth = 0.0 if azimuth >= 2 * math.pi else azimuth  # (−tiny) % 2π rounds to 2π
    rotation = pascal_pose_to_rotmat(azimuth, elevation, 0.0)
    z = centre / dist_m
    x = np.cross([0.0, 1.0, 0.0], z)  # horizontal: the car's up axis is −y of the camera
    x /= np.linalg.norm(x)
    look = np.stack([x, np.cross(z, x), z])
    return KittiPose(azimuth=azimuth, elevation=elevation, theta=0.0, distance=dist_m / max(h, w, l),
                     distance_m=dist_m, rotation=rotation, look=look, centre_cam2=centre)


# --------------------------------------------------------------------------------------------------- crops
def virtual_crop(image: np.ndarray, label: KittiLabel, P2: np.ndarray, pose: KittiPose | None = None,
                 out_size: int = 256, box_fraction: float = 200.0 / 256.0, downscale: float = 1.0
                 ) -> tuple[np.ndarray, list[float], float]:
    """Render the photo as seen by the virtual camera of :func:`kitti_pose`.

    Args:
        image: (H, W, 3) uint8 RGB, the photo (shrunk by ``downscale`` if it was read downscaled).
    Returns:
        crop (out_size, out_size, 3) uint8, white outside the photo; the label's 2-D box in the crop
        (x0, y0, x1, y1), pixel edges, clipped to the crop; the virtual focal length in pixels. The box centre
        projects to (out_size/2, out_size/2); the 2-D box's longer side is ``box_fraction·out_size`` (less if
        the box is off-centre and would leave the crop).
    """
    pose = pose or kitti_pose(label, P2)
    K_edge = _to_edge_convention(P2[:, :3])  # pixel coordinates of the project: + 0.5
    K_edge[:2] *= downscale  # pixel edges scale exactly with the image
    Q = pose.look
    # the 2-D box corners as rays of the virtual camera, normalised image coordinates
    x0, y0, x1, y1 = (c * downscale for c in label.edge_box)
    corners = np.array([[x0, y0, 1.0], [x1, y0, 1.0], [x1, y1, 1.0], [x0, y1, 1.0]])
    rays = (Q @ np.linalg.solve(K_edge, corners.T)).T
    if np.any(rays[:, 2] <= 1e-6):
        raise KittiError("the 2-D box reaches behind the virtual camera")
    xy = rays[:, :2] / rays[:, 2:]
    long_side = float(max(np.ptp(xy[:, 0]), np.ptp(xy[:, 1])))
    reach = float(np.abs(xy).max())
    if not long_side > 0:
        raise KittiError(f"degenerate 2-D box {label.box}")
    f_v = box_fraction * out_size / long_side
    if reach > 0:
        f_v = min(f_v, out_size / 2 / reach)
    K_v = np.array([[f_v, 0.0, out_size / 2], [0.0, f_v, out_size / 2], [0.0, 0.0, 1.0]])
    H_edge = K_v @ Q @ np.linalg.inv(K_edge)  # photo → crop, project pixel coordinates
    shift = np.array([[1.0, 0.0, -0.5], [0.0, 1.0, -0.5], [0.0, 0.0, 1.0]])  # project → OpenCV (centres at ints)
    H_cv = shift @ H_edge @ np.linalg.inv(shift)
    magnification = f_v / float(K_edge[0, 0])
    src = cv2.GaussianBlur(image, (0, 0), 0.4 / magnification) if magnification < 0.8 else image
    crop = cv2.warpPerspective(src, H_cv, (out_size, out_size), flags=cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=(255, 255, 255))
    uv = xy * f_v + out_size / 2
    box = [float(np.clip(uv[:, 0].min(), 0, out_size)), float(np.clip(uv[:, 1].min(), 0, out_size)),
           float(np.clip(uv[:, 0].max(), 0, out_size)), float(np.clip(uv[:, 1].max(), 0, out_size))]
    return crop, box, float(f_v)


def _to_edge_convention(K: np.ndarray) -> np.ndarray:
    K = K.copy()
    K[0, 2] += 0.5
    K[1, 2] += 0.5
    return K


# --------------------------------------------------------------------------------------------------- split
def read_split_file(path: str | Path) -> dict[str, str]:
    """{key: 'train' | 'test'} from a split file.

    Accepted forms: JSON ``{"train": [keys], "test": [keys]}`` (``"val"`` counts as test), or text lines
    ``<key> <train|test|val>`` (whitespace or comma separated, '#' comments). A key is a frame ("000123",
    an extension is dropped) or one object, "<frame>_<row>" with the 0-based row of the label file."""
    path = Path(path)
    text = path.read_text()
    out: dict[str, str] = {}

    def put(key: str, split: str, where: str) -> None:
        split = split.strip().lower()
        if split not in ("train", "test", "val"):
            raise KittiError(f"{path}{where}: split must be train, test or val, got {split!r}")
        key = Path(key.strip()).stem if key.strip().lower().endswith((".png", ".txt")) else key.strip()
        split = "test" if split == "val" else split
        if out.get(key, split) != split:
            raise KittiError(f"{path}{where}: {key!r} is listed in both train and test")
        out[key] = split

    if text.lstrip().startswith("{"):
        try:
            data = json.loads(text)
        except ValueError as exc:
            raise KittiError(f"{path}: invalid JSON ({exc})") from None
        for split, keys in data.items():
            if not isinstance(keys, list):
                raise KittiError(f"{path}: '{split}' must be a list of frame or object ids")
            for key in keys:
                put(str(key), split, f" ({split})")
        return out
    for n, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0].replace(",", " ").strip()
        if not line:
            continue
        parts = line.split()
        if len(parts) != 2:
            raise KittiError(f"{path}:{n}: expected '<frame or object id> <train|test|val>', got {line!r}")
        put(parts[0], parts[1], f":{n}")
    return out


def hashed_split(frame: str, test_fraction: float = 0.25) -> str:
    """Deterministic frame-level split used when no split file is given (stable across runs and machines)."""
    h = int.from_bytes(hashlib.sha1(frame.encode()).digest()[:8], "big") / 2.0 ** 64
    return "test" if h < test_fraction else "train"

"""PASCAL3D+ annotations: the ``record`` of ``Annotations/<cls>_<db>/<stem>.mat`` and the Image_sets lists.

Layout of a PASCAL3D+ root::

    Images/<cls>_imagenet/<stem>.JPEG
    Annotations/<cls>_imagenet/<stem>.mat      record.objects(k).{class, bbox, truncated, occluded, difficult,
                                               cad_index, viewpoint.{azimuth, elevation, theta, distance, focal,
                                               px, py, viewport, azimuth_coarse, elevation_coarse}}
    Image_sets/<cls>_imagenet_{train,val}.txt  one <stem> a line
    CAD/<cls>/NN.off

Angles in the .mat files are degrees; the pose convention is the one of ``project_3d.m``, so the
rotation is :func:`meshpose.geometry.pose.pascal_pose_to_rotmat`. An object whose ``distance`` is 0 was only
annotated coarsely: its pose is (azimuth_coarse, elevation_coarse, θ = 0) and it is flagged ``coarse``.

Pixel coordinates here follow the project convention (docs/CONTRACTS.md): pixel (row i, column j) has its
centre at (j + 0.5, i + 0.5). MATLAB's 1-based pixel k has its centre at k, so a MATLAB coordinate x becomes
x − 0.5 and an inclusive 1-based box [x1, y1, x2, y2] becomes the edges [x1 − 1, y1 − 1, x2, y2].
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from meshpose.backends.crop import CropTransform, centred_transform, warp_to_canvas
from meshpose.geometry.pose import pascal_pose_to_rotmat

__all__ = ["PascalObject", "PascalRecord", "Pascal3DError", "load_record", "parse_record", "read_image_set",
           "object_rotation", "square_crop_transform", "crop_square", "CROP_SIZE", "BOX_FRACTION",
           "IMAGE_EXTENSIONS"]

CROP_SIZE = 256  # side of the written object crops, pixels
BOX_FRACTION = 200.0 / 256.0  # the box's longer side fills this fraction of the crop (Zero-1-to-3's 200 of 256)
IMAGE_EXTENSIONS = (".JPEG", ".jpeg", ".jpg", ".JPG", ".png", ".PNG")


class Pascal3DError(ValueError):
    """An annotation file cannot be used; the message says why."""


@dataclass(frozen=True)
class PascalObject:
    """One annotated object of a record, angles in degrees, boxes/points in project pixel coordinates."""

    index: int  # position in record.objects (0-based)
    cls: str
    box: tuple[float, float, float, float] | None  # (x0, y0, x1, y1) pixel edges
    truncated: bool
    occluded: bool
    difficult: bool
    cad_index: int | None
    azimuth_deg: float | None  # None: no usable viewpoint
    elevation_deg: float | None
    theta_deg: float
    distance: float  # CAD units; 0 for coarse annotations
    focal: float | None
    viewport: float | None
    principal: tuple[float, float] | None  # (u, v) where the object's origin projects, project coordinates
    coarse: bool

    @property
    def has_pose(self) -> bool:
        return self.azimuth_deg is not None and self.elevation_deg is not None


@dataclass(frozen=True)
class PascalRecord:
    filename: str | None
    width: int | None
    height: int | None
    objects: list[PascalObject]


# ------------------------------------------------------------------------------------------------- parsing
def load_record(path: str | Path) -> PascalRecord:
    """Read ``record`` from a PASCAL3D+ annotation .mat file. Raises :class:`Pascal3DError`."""
    from scipy.io import loadmat

    path = Path(path)
    try:
        mat = loadmat(str(path), squeeze_me=True, struct_as_record=False)
    except Exception as exc:  # scipy raises ValueError, TypeError, OSError… for broken files
        raise Pascal3DError(f"{path}: not a readable .mat file ({exc})") from None
    if "record" not in mat:
        raise Pascal3DError(f"{path}: no 'record' variable (has {sorted(k for k in mat if not k.startswith('_'))})")
    return parse_record(mat["record"], str(path))


def parse_record(record, where: str = "record") -> PascalRecord:
    """Parse a ``record`` as returned by ``loadmat(squeeze_me=True, struct_as_record=False)``.

    Tolerates the nestings loadmat produces: a single object is a struct, several are an array of structs
    (a struct array or a cell array), and an empty field is an empty array."""
    record = _unwrap(record)
    if record is None:
        raise Pascal3DError(f"{where}: empty record")
    size = _unwrap(_get(record, "size"))
    width = _int(_get(size, "width")) if size is not None else None
    height = _int(_get(size, "height")) if size is not None else None
    objects = []
    for k, obj in enumerate(_as_list(_get(record, "objects"))):
        objects.append(_parse_object(k, obj))
    return PascalRecord(filename=_str(_get(record, "filename")), width=width, height=height, objects=objects)


def _parse_object(k: int, obj) -> PascalObject:
    cls = _str(_get(obj, "class")) or ""
    box = _box(_get(obj, "bbox"))
    vp = _unwrap(_get(obj, "viewpoint"))
    azimuth = elevation = focal = viewport = principal = None
    theta, distance, coarse = 0.0, 0.0, False
    if vp is not None:
        distance = _float(_get(vp, "distance")) or 0.0
        fine_az, fine_el = _float(_get(vp, "azimuth")), _float(_get(vp, "elevation"))
        if distance > 0 and fine_az is not None and fine_el is not None:
            azimuth, elevation = fine_az, fine_el
            theta = _float(_get(vp, "theta")) or 0.0
        else:  # distance 0: only the coarse angles are known
            coarse = True
            azimuth, elevation = _float(_get(vp, "azimuth_coarse")), _float(_get(vp, "elevation_coarse"))
            if azimuth is None or elevation is None:
                azimuth, elevation = fine_az, fine_el
        focal, viewport = _float(_get(vp, "focal")), _float(_get(vp, "viewport"))
        px, py = _float(_get(vp, "px")), _float(_get(vp, "py"))
        if px is not None and py is not None and math.isfinite(px) and math.isfinite(py):
            principal = (px - 0.5, py - 0.5)
    if azimuth is not None and not (math.isfinite(azimuth) and math.isfinite(elevation)):
        azimuth = elevation = None
    return PascalObject(index=k, cls=cls, box=box, truncated=bool(_int(_get(obj, "truncated")) or 0),
                        occluded=bool(_int(_get(obj, "occluded")) or 0),
                        difficult=bool(_int(_get(obj, "difficult")) or 0), cad_index=_int(_get(obj, "cad_index")),
                        azimuth_deg=azimuth, elevation_deg=elevation, theta_deg=theta, distance=float(distance),
                        focal=focal, viewport=viewport, principal=principal, coarse=coarse)


def read_image_set(root: str | Path, cls: str, name: str, db: str = "imagenet") -> list[str]:
    """Stems listed in ``Image_sets/<cls>_<db>_<name>.txt`` (blank lines and '#' comments skipped)."""
    path = Path(root) / "Image_sets" / f"{cls}_{db}_{name}.txt"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: image set list missing")
    stems = []
    for line in path.read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            stems.append(line.split()[0])
    return stems


def object_rotation(obj: PascalObject) -> np.ndarray:
    """(3, 3) float64 world(object)→camera rotation of an object with a pose."""
    if not obj.has_pose:
        raise ValueError(f"object {obj.index} has no viewpoint")
    return pascal_pose_to_rotmat(np.radians(obj.azimuth_deg), np.radians(obj.elevation_deg),
                                 np.radians(obj.theta_deg))


# --------------------------------------------------------------------------------------------------- crops
def square_crop_transform(box, centre=None, out_size: int = CROP_SIZE,
                          box_fraction: float = BOX_FRACTION) -> CropTransform:
    """Similarity (no rotation) from image to an ``out_size`` square centred on ``centre``.

    Args:
        box: (x0, y0, x1, y1) object box, pixel edges. centre: (u, v) of the object centre; None = box centre.
    The box's longer side becomes ``box_fraction·out_size`` pixels, or less if the box would otherwise leave
    the square (an off-centre ``centre``)."""
    x0, y0, x1, y1 = (float(c) for c in box)
    long_side = max(x1 - x0, y1 - y0)
    if not long_side > 0:
        raise ValueError(f"degenerate box {box}")
    cu, cv = ((x0 + x1) / 2, (y0 + y1) / 2) if centre is None else (float(centre[0]), float(centre[1]))
    reach = max(abs(x0 - cu), abs(x1 - cu), abs(y0 - cv), abs(y1 - cv))
    scale = box_fraction * out_size / long_side
    if reach > 0:
        scale = min(scale, out_size / 2 / reach)
    return centred_transform((cu, cv), scale, out_size)


def crop_square(image: np.ndarray, transform: CropTransform, out_size: int = CROP_SIZE) -> np.ndarray:
    """Warp (H, W, 3) uint8 RGB by ``transform`` into (out_size, out_size, 3) uint8, white outside the image
    (``meshpose.backends.crop.warp_to_canvas``: anti-aliased when downscaling, bilinear)."""
    return warp_to_canvas(image, transform, out_size, blur_below=0.8)


# ------------------------------------------------------------------------------------------ loadmat helpers
def _get(obj, name):
    if obj is None:
        return None
    if isinstance(obj, dict):
        return obj.get(name)
    if isinstance(obj, np.void) and obj.dtype.names:
        return obj[name] if name in obj.dtype.names else None
    return getattr(obj, name, None)


def _unwrap(value):
    """A struct stays a struct; a 0-d / single-element object array → its element; an empty array → None."""
    while isinstance(value, np.ndarray):
        if value.size == 0:
            return None
        if value.size == 1 and (value.dtype == object or value.dtype.names):
            value = value.reshape(-1)[0]
            continue
        return value
    return value


def _as_list(value) -> list:
    if value is None:
        return []
    if isinstance(value, np.ndarray):
        if value.dtype == object or value.dtype.names:
            return [v for v in value.reshape(-1) if _unwrap(v) is not None]
        return []
    return [value]


def _float(value) -> float | None:
    value = _unwrap(value)
    if value is None or isinstance(value, str):
        return None
    try:
        a = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        return None
    return float(a[0]) if a.size else None


def _int(value) -> int | None:
    f = _float(value)
    return int(round(f)) if f is not None and math.isfinite(f) else None


def _str(value) -> str | None:
    value = _unwrap(value)
    if value is None:
        return None
    if isinstance(value, bytes):
        return value.decode(errors="replace").strip()
    if isinstance(value, np.ndarray):  # char arrays that did not squeeze to str
        return "".join(str(c) for c in value.reshape(-1)).strip()
    return str(value).strip()


def _box(value) -> tuple[float, float, float, float] | None:
    value = _unwrap(value)
    if value is None:
        return None
    try:
        a = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        return None
    if a.size != 4 or not np.all(np.isfinite(a)):
        return None
    x1, y1, x2, y2 = a
    box = (float(x1 - 1), float(y1 - 1), float(x2), float(y2))
    return box if box[2] > box[0] and box[3] > box[1] else None

"""Pose estimation of new images with a trained model: the inference wrapper behind ``pipeline predict``.

``PoseEstimator.load(model_dir)`` reads the merge stage's folder (``encoder.pt`` and ``category_mesh.npz``, the
category neural mesh) and builds the pose grid once; ``predict(image)`` then

1. **locates** the object: a given box (x0, y0, x1, y1) is used as is; otherwise the image is segmented with the
   ``threshold`` segmenter when its border is mostly white (a product shot, a synthetic render), else with
   ``grabcut`` started from a centred box (5 % margin), and the box is the mask's bounding box;
2. **crops** it the way ``evaluate`` crops real test images: centred on the box centre, the box's long side
   scaled to a fraction ("fit") of the virtual camera's image, white outside the photo, anti-aliased when
   downscaling; the background inside the crop is kept. A box's size depends on the viewpoint (a car seen from
   the front has a shorter box than from the side), so the fast mode tries every fit of ``FIT_SEARCH`` (0.50 …
   0.90) and keeps the crop whose best hypothesis scores highest; reference mode uses ``CROP_FIT`` = 0.78 (the
   fit of the training crops, 200/256);
3. **estimates** the pose by render-and-compare against the category mesh (``mode='fast'``: the precomputed
   grid + gradient refinement of the best distinct poses; ``'reference'``: NeMo-style rasterised search) and
   returns the top-k :class:`PoseHypothesis`, best first.

Frames. A hypothesis's ``rotation`` maps the *learned category frame* to the camera of the crop
(x_cam = R·X + (0, 0, −distance), DESIGN §3); its angles are the PASCAL3D+ (azimuth, elevation, theta) of that
rotation, radians. The learned frame is the anchor instance's frame (its input camera sits at azimuth 0,
elevation 0), not a data set's object frame: the two differ by one fixed rotation A. As in the zero-annotation
protocol, a single annotated image gives it, ``A = R_predᵀ·R_true`` (:func:`meshpose.metrics.alignment_from_one`);
pass it as ``alignment`` to :meth:`PoseEstimator.load` or :meth:`PoseEstimator.predict` and every hypothesis is
returned as ``R·A`` (object frame → camera), with its angles recomputed.

Overlay. :meth:`PoseEstimator.overlay` draws a hypothesis on the *original* image: the frame's axes (x red,
y green, z blue) and the box of the category's mean half-extents (:data:`CATEGORY_HALF_EXTENTS`, the mean of the
procedural shapes of the synthetic world, unit length along y; other categories fall back to the car's
(0.25, 0.5, 0.2)). The crop is a scale + shift, so the crop's camera seen in original pixels is the same pinhole
with focal ``f / scale`` and principal point at the box centre (:meth:`CropInfo.project`); no image is warped
back. Without an alignment the box is drawn in the learned frame, so its long side follows the learned frame's
y axis, which may be turned (about the up axis) against the object's length.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
import torch

from meshpose.backends.crop import CropTransform, mask_bbox, warp_to_canvas
from meshpose.geometry.pose import project_points, rotmat_to_pascal_pose
from meshpose.imageio import read_image_rgb
from meshpose.model.camera import VirtualCamera
from meshpose.model.pose_search import PoseGrid, PoseHypothesis
from schemas.merge import CATEGORY_MESH_NPZ
from schemas.npz import read_npz
from schemas.parquet import ArtifactError
from stages.checkpoints import load_encoder

__all__ = ["PoseEstimator", "PoseHypothesis", "Prediction", "CropInfo", "ObjectNotFoundError",
           "CATEGORY_HALF_EXTENTS", "DEFAULT_HALF_EXTENT", "CROP_FIT", "FIT_SEARCH", "WHITE_BORDER_FRACTION", "as_rgb",
           "is_white_background", "locate_object", "crop_object", "resolve_model_dir", "check_rotation"]

Box = tuple[float, float, float, float]

CROP_FIT = 0.78  # box long side / virtual image side (evaluate's real-data crop; 200/256 of the training crops)
# Fits tried by the fast mode (BENCHMARKS.md "Predict": box-crop acc30 0.56 at 0.78 alone, 0.92 with the search)
FIT_SEARCH: tuple[float, ...] = tuple(round(0.50 + 0.04 * i, 2) for i in range(11))
WHITE_BORDER_FRACTION = 0.8  # border pixels that must be near-white (≥ 235 in every channel) for 'threshold'
WHITE_LEVEL = 235
DEFAULT_HALF_EXTENT = (0.25, 0.5, 0.2)
# Mean half-extents (x width, y length, z height) of meshpose.synth.shapes' procedural instances (unit length).
CATEGORY_HALF_EXTENTS: dict[str, tuple[float, float, float]] = {
    "car": (0.22, 0.5, 0.21),
    "bus": (0.13, 0.5, 0.18),
    "aeroplane": (0.41, 0.5, 0.13),
}


class ObjectNotFoundError(ValueError):
    """No object could be located in the image (``reason`` from the segmenter); give a box instead."""

    def __init__(self, reason: str):
        super().__init__(f"no object located ({reason}); pass a box (x0,y0,x1,y1)")
        self.reason = reason


# ------------------------------------------------------------------------------------------------ crop info
@dataclass(frozen=True)
class CropInfo:
    """Where the object was found and how the image was cropped for the virtual camera.

    Attributes:
        box: (x0, y0, x1, y1) float pixels of the original image (pixel-centre convention, x1/y1 exclusive edges).
        located_by: 'box' (given), 'threshold' or 'grabcut' (segmented).
        transform: original → crop pixels, ``crop_uv = scale·uv + offset``.
        camera: the virtual camera of the crop (image_size S, focal_px, distance).
        image_shape: (H, W) of the original image.
        mask: (H, W) bool segmentation mask when segmented, else None.
        fit: the box's long side as a fraction of the crop's side (the one chosen when several were tried).
    """

    box: Box
    located_by: str
    transform: CropTransform
    camera: VirtualCamera
    image_shape: tuple[int, int]
    mask: np.ndarray | None = field(default=None, repr=False, compare=False)
    fit: float | None = None

    @property
    def focal_px(self) -> float:
        """Focal length of the crop's camera in original-image pixels, ``f / scale``."""
        return self.camera.focal_px / self.transform.scale

    @property
    def principal(self) -> tuple[float, float]:
        """Principal point of the crop's camera in original-image pixels: the box centre."""
        S = self.camera.image_size
        u, v = self.transform.invert([S / 2.0, S / 2.0])
        return float(u), float(v)

    def project(self, points, rotation) -> np.ndarray:
        """Object-frame points (N, 3) at ``rotation`` (3, 3, frame → camera) → (N, 2) original-image pixels (u, v).

        Equal to projecting with the crop's camera and mapping back with ``transform.invert``."""
        uv, _ = project_points(np.asarray(points, float), np.asarray(rotation, float),
                               np.array([0.0, 0.0, -self.camera.distance]), self.focal_px, np.array(self.principal))
        return uv

    def to_dict(self) -> dict[str, Any]:
        """JSON-able summary (no mask)."""
        return {"box": [float(b) for b in self.box], "located_by": self.located_by,
                "crop_scale": float(self.transform.scale),
                "crop_offset": [float(self.transform.offset_u), float(self.transform.offset_v)],
                "crop_size": int(self.camera.image_size), "focal_px": float(self.focal_px),
                "principal": list(self.principal), "distance": float(self.camera.distance),
                "fit": None if self.fit is None else float(self.fit)}


@dataclass
class Prediction:
    """The result of :meth:`PoseEstimator.estimate`: hypotheses (best first), the crop, and the RGB image used."""

    hypotheses: list[PoseHypothesis]
    crop: CropInfo
    image: np.ndarray


# --------------------------------------------------------------------------------------------- image helpers
def as_rgb(image) -> tuple[np.ndarray, float]:
    """An image path or array → ((H, W, 3) uint8 RGB, downscale factor applied on reading).

    Arrays: (H, W) gray, (H, W, 3) RGB or (H, W, 4) RGBA (composited on white), uint8. Paths are read with
    :func:`meshpose.imageio.read_image_rgb` (raises ``ImageReadError``; images over 4096 px are downscaled)."""
    if isinstance(image, (str, Path)):
        loaded = read_image_rgb(image)
        return loaded.image, loaded.downscale
    a = np.asarray(image)
    if a.dtype != np.uint8:
        raise ValueError(f"image must be uint8, got {a.dtype}")
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, axis=2)
    elif a.ndim == 3 and a.shape[2] == 4:
        alpha = a[..., 3:4].astype(np.float32) / 255.0
        a = np.clip(a[..., :3] * alpha + 255.0 * (1 - alpha) + 0.5, 0, 255).astype(np.uint8)
    if a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"image must be (H, W, 3) RGB, got shape {a.shape}")
    return np.ascontiguousarray(a), 1.0


def is_white_background(image: np.ndarray, fraction: float = WHITE_BORDER_FRACTION) -> bool:
    """True when at least ``fraction`` of the border pixels of (H, W, 3) uint8 are near-white (all ≥ 235)."""
    border = np.concatenate([image[0], image[-1], image[:, 0], image[:, -1]])
    return float(np.mean(border.min(axis=1) >= WHITE_LEVEL)) >= fraction


def locate_object(image: np.ndarray, box: Box | None = None) -> tuple[Box, str, np.ndarray | None]:
    """The object's box in (H, W, 3) uint8 RGB → (box (x0, y0, x1, y1) px, located_by, mask or None).

    A given box is checked and returned. Otherwise: 'threshold' segmentation on a white background, 'grabcut'
    from a centred box else (or when thresholding finds nothing); the box is the mask's bounding box.
    Raises :class:`ObjectNotFoundError` when segmentation finds nothing usable."""
    if box is not None:
        x0, y0, x1, y1 = (float(b) for b in box)
        if not (np.isfinite([x0, y0, x1, y1]).all() and x1 > x0 and y1 > y0):
            raise ValueError(f"box must be (x0, y0, x1, y1) with x1 > x0 and y1 > y0, got {tuple(box)}")
        return (x0, y0, x1, y1), "box", None
    from meshpose.backends.segment import build_segmenter

    methods = ["threshold", "grabcut"] if is_white_background(image) else ["grabcut"]
    reasons = []
    for name in methods:
        result = build_segmenter(name)(image, None)
        if result.ok:
            j0, i0, j1, i1 = mask_bbox(result.mask)
            return (float(j0), float(i0), float(j1 + 1), float(i1 + 1)), name, result.mask
        reasons.append(f"{name}: {result.reject_reason}")
    raise ObjectNotFoundError("; ".join(reasons))


def crop_object(image: np.ndarray, box: Box, camera: VirtualCamera, fit: float = CROP_FIT
                ) -> tuple[np.ndarray, CropTransform]:
    """Crop (H, W, 3) uint8 so the box centre is the image centre and its long side ``fit``·S pixels.

    Returns the (S, S, 3) uint8 crop (white outside the photo) and the original → crop :class:`CropTransform`.
    Downscaling pre-blurs with σ = 0.4/scale (as evaluate and crop_on_white), only around the crop's region."""
    S = camera.image_size
    x0, y0, x1, y1 = box
    s = fit * S / max(x1 - x0, y1 - y0)
    cu, cv = (x0 + x1) / 2.0, (y0 + y1) / 2.0
    transform = CropTransform(s, S / 2.0 - s * cu, S / 2.0 - s * cv)
    return warp_to_canvas(image, transform, S, blur_below=0.8), transform


def check_rotation(A, what: str = "alignment") -> np.ndarray:
    """A 3×3 rotation (9 values accepted) as float64, or ValueError."""
    A = np.asarray(A, dtype=np.float64)
    if A.size != 9:
        raise ValueError(f"{what} must be a 3×3 rotation, got shape {A.shape}")
    A = A.reshape(3, 3)
    if not (np.isfinite(A).all() and np.allclose(A @ A.T, np.eye(3), atol=1e-4) and np.linalg.det(A) > 0):
        raise ValueError(f"{what} is not a rotation (orthonormal, det +1): {A.tolist()}")
    return A


def resolve_model_dir(model_dir: str | Path) -> Path:
    """The merge folder: ``model_dir`` itself, or ``model_dir/artifacts/merge`` when given a workspace root."""
    path = Path(model_dir).expanduser()
    if not (path / "encoder.pt").is_file() and (path / "artifacts" / "merge" / "encoder.pt").is_file():
        path = path / "artifacts" / "merge"
    if not path.is_dir():
        raise ArtifactError(f"{path}: model folder not found (expected a trained workspace's artifacts/merge)")
    return path


def _category_of(model_dir: Path) -> str | None:
    try:
        manifest = json.loads((model_dir / "manifest.json").read_text())
        return str(manifest["config"]["base"]["category"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _arange(low: float, high: float, step: float) -> np.ndarray:
    return np.arange(low, high + step / 2, step)


def _evaluate_grid_degrees() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The fast-mode grid of ``stages.evaluate.Config``'s defaults (degrees)."""
    from stages.evaluate import Config

    cfg = Config()
    return (np.arange(0.0, 360.0, cfg.azimuth_step_deg), _arange(*cfg.elevation_deg), _arange(*cfg.theta_deg))


# ------------------------------------------------------------------------------------------------ estimator
class PoseEstimator:
    """Category-level pose of new images with a trained model (the merge stage's folder).

    Use :meth:`load`; then :meth:`predict` (hypotheses), :meth:`estimate` (hypotheses + crop) and
    :meth:`overlay` (a picture). See the module docstring for frames and the crop."""

    def __init__(self, encoder: torch.nn.Module, camera: VirtualCamera, vertices: np.ndarray, faces: np.ndarray,
                 features: np.ndarray, *, mode: Literal["fast", "reference"] = "fast", grid: PoseGrid | None = None,
                 refine_steps: int = 30, alignment=None, category: str | None = None,
                 extent: tuple[float, float, float] | None = None, model_dir: Path | None = None,
                 crop_fit: float | tuple[float, ...] | list[float] | None = None):
        if mode not in ("fast", "reference"):
            raise ValueError(f"mode must be 'fast' or 'reference', got {mode!r}")
        if mode == "fast" and grid is None:
            raise ValueError("fast mode needs a PoseGrid")
        self.encoder, self.camera, self.mode, self.grid = encoder, camera, mode, grid
        self.vertices = np.asarray(vertices, np.float32)
        self.faces = np.asarray(faces, np.int64)
        self.features = torch.as_tensor(np.asarray(features, np.float32))
        self.refine_steps = int(refine_steps)
        self.alignment = None if alignment is None else check_rotation(alignment)
        self.category = category
        self.extent = tuple(float(e) for e in (extent or CATEGORY_HALF_EXTENTS.get(category or "",
                                                                                    DEFAULT_HALF_EXTENT)))
        self.model_dir = model_dir
        if crop_fit is None:
            crop_fit = FIT_SEARCH if mode == "fast" else CROP_FIT
        fits = tuple(float(f) for f in (crop_fit if isinstance(crop_fit, (tuple, list)) else (crop_fit,)))
        if not fits or not all(0.05 <= f <= 1.5 for f in fits):
            raise ValueError(f"crop_fit must be one or more values in [0.05, 1.5], got {crop_fit}")
        self.crop_fits = fits

    @classmethod
    def load(cls, model_dir: str | Path, mode: Literal["fast", "reference"] = "fast", grid=None,
             refine_steps: int = 30, alignment=None, device: str = "cpu",
             extent: tuple[float, float, float] | None = None,
             crop_fit: float | tuple[float, ...] | list[float] | None = None) -> PoseEstimator:
        """Read a trained model and build the pose grid once.

        Args:
            model_dir: the merge stage's folder (``artifacts/merge``: encoder.pt, category_mesh.npz), or a
                workspace root holding it.
            mode: 'fast' (grid + refinement, as evaluate's default) or 'reference' (NeMo-style, slow).
            grid: fast mode's poses: None → evaluate's defaults (azimuth step 7.5°, elevation −60..75°, theta
                −45..45°, step 7.5°); a (azimuth_deg, elevation_deg, theta_deg) triple of 1-D degree sequences; or
                a prebuilt :class:`PoseGrid` for this model's camera.
            refine_steps: gradient steps refining each kept grid pose (fast mode).
            alignment: optional 3×3 rotation A (learned frame ← object frame, ``R_object = R·A``).
            device: 'cpu', 'cuda', 'auto'.
            extent: half-extents of the overlay box; default from the model's category.
            crop_fit: the box's long side as a fraction of the virtual image: one value, or several to try
                (the crop whose best hypothesis scores highest wins); None → ``FIT_SEARCH`` in fast mode,
                ``CROP_FIT`` (0.78, as evaluate) in reference mode.
        """
        from meshpose.model.trainer import resolve_device

        folder = resolve_model_dir(model_dir)
        dev = resolve_device(device)
        encoder, settings = load_encoder(folder / "encoder.pt", device=dev)
        mesh = read_npz(folder / "category_mesh.npz", CATEGORY_MESH_NPZ)
        camera = VirtualCamera(image_size=settings["image_size"], focal_px=settings["focal_px"],
                               distance=settings["distance"], feature_stride=settings["stride"])
        pose_grid = None
        if mode == "fast":
            if isinstance(grid, PoseGrid):
                pose_grid = grid
            else:
                axes = _evaluate_grid_degrees() if grid is None else grid
                if len(axes) != 3:
                    raise ValueError("grid must be a PoseGrid or (azimuth_deg, elevation_deg, theta_deg)")
                pose_grid = PoseGrid.build(mesh["vertices"], camera, *axes, device=dev)
            if (pose_grid.image_size, round(pose_grid.focal_px, 6), pose_grid.distance) != \
                    (camera.image_size, round(camera.focal_px, 6), camera.distance):
                raise ValueError("the PoseGrid was built for another camera than this model's")
        return cls(encoder, camera, mesh["vertices"], mesh["faces"], mesh["features"], mode=mode, grid=pose_grid,
                   refine_steps=refine_steps, alignment=alignment, category=_category_of(folder), extent=extent,
                   model_dir=folder, crop_fit=crop_fit)

    # -------------------------------------------------------------------------------------------- predict
    def predict(self, image, box: Box | None = None, top_k: int = 3, alignment=None) -> list[PoseHypothesis]:
        """Top-k pose hypotheses of the object in ``image``, best (highest score) first.

        Args:
            image: (H, W, 3) uint8 RGB array (or gray / RGBA) or an image file path.
            box: optional (x0, y0, x1, y1) object box in the image's pixels; located by segmentation otherwise.
            top_k: at most this many distinct hypotheses (fewer when refined grid modes converge onto the same
                pose; reference mode returns one).
            alignment: 3×3 rotation overriding the one given to :meth:`load` (``R_object = R·A``).
        Returns:
            list of :class:`PoseHypothesis` (rotation (3, 3) float64 frame → camera; azimuth, elevation, theta
            radians; score, higher is better).
        """
        return self.estimate(image, box, top_k, alignment).hypotheses

    def estimate(self, image, box: Box | None = None, top_k: int = 3, alignment=None) -> Prediction:
        """As :meth:`predict`, also returning the crop (for :meth:`overlay`) and the RGB image used.

        A path's image may have been downscaled on reading (sides over 4096 px): ``box`` is given in the file's
        pixels and scaled accordingly; the returned crop and image are in the downscaled pixels."""
        if top_k < 1:
            raise ValueError(f"top_k must be ≥ 1, got {top_k}")
        rgb, downscale = as_rgb(image)
        if box is not None and downscale != 1.0:
            box = tuple(float(b) * downscale for b in box)
        box_px, located_by, mask = locate_object(rgb, box)
        candidates = [crop_object(rgb, box_px, self.camera, fit) for fit in self.crop_fits]
        per_fit = self.estimate_crops(np.stack([crop for crop, _ in candidates]), top_k)
        best = max(range(len(per_fit)), key=lambda i: per_fit[i][0].score if per_fit[i] else -np.inf)
        info = CropInfo(box_px, located_by, candidates[best][1], self.camera, rgb.shape[:2], mask,
                        fit=self.crop_fits[best])
        hyps = per_fit[best]
        A = self.alignment if alignment is None else check_rotation(alignment)
        if A is not None:
            hyps = [aligned(h, A) for h in hyps]
        return Prediction(hyps, info, rgb)

    def estimate_crops(self, crops: np.ndarray, top_k: int = 3) -> list[list[PoseHypothesis]]:
        """Hypotheses (learned frame, best first) for (N, S, S, 3) uint8 crops already in the virtual camera."""
        from meshpose.model.trainer import extract_features

        crops = np.asarray(crops)
        S = self.camera.image_size
        if crops.ndim != 4 or crops.shape[1:] != (S, S, 3):
            raise ValueError(f"crops must be (N, {S}, {S}, 3) uint8, got {crops.shape}")
        maps = extract_features(self.encoder, crops, batch_size=16)
        out = []
        for fmap in maps:
            if self.mode == "fast":
                from meshpose.model.pose_search import estimate_pose

                hyps = estimate_pose(fmap, self.vertices, self.features.to(fmap.device), self.camera, self.grid,
                                     top_k=top_k, refine_steps=self.refine_steps)
            else:
                from meshpose.model.pose_reference import estimate_pose_reference

                hyps = estimate_pose_reference(fmap, self.vertices, self.faces, self.features.to(fmap.device),
                                               self.camera)[:top_k]
            out.append(sorted(hyps, key=lambda h: -h.score))
        return out

    # -------------------------------------------------------------------------------------------- overlay
    def overlay(self, image, hypothesis: PoseHypothesis, crop_info: CropInfo | None = None, label: str | None = None
                ) -> np.ndarray:
        """(H, W, 3) uint8 RGB copy of ``image`` with ``hypothesis`` drawn in the original image's pixels: the
        frame's axes (x red, y green, z blue) and the box of half-extents ``self.extent``.

        ``crop_info``: from :meth:`estimate` (``Prediction.crop``); None → estimated again (the crop depends on
        the fit the estimate chooses).
        ``label``: text written at the top left (default: score and angles in degrees; '' for none)."""
        from meshpose.viz import draw_pose_axes

        rgb, _ = as_rgb(image)
        if crop_info is None:
            crop_info = self.estimate(rgb, top_k=1).crop
        if tuple(rgb.shape[:2]) != tuple(crop_info.image_shape):
            raise ValueError(f"image is {rgb.shape[:2]} but the crop was made on {crop_info.image_shape}")
        H, W = rgb.shape[:2]
        thickness = max(2, round(max(H, W) / 300))
        out = draw_pose_axes(rgb, np.asarray(hypothesis.rotation, float), crop_info.camera.distance,
                             crop_info.focal_px, crop_info.principal, extent=self.extent, thickness=thickness)
        if label is None:
            label = (f"az {np.degrees(hypothesis.azimuth):.0f} el {np.degrees(hypothesis.elevation):.0f} "
                     f"th {np.degrees(hypothesis.theta):.0f} score {hypothesis.score:.2f}")
        if label:
            (w1, h1), _ = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, 1.0, 1)
            scale = max(0.25, min(max(H, W) / 900, (W - 6) / w1))
            org = (3, int(round(h1 * scale)) + 4)
            cv2.putText(out, label, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255),
                        max(2, round(3 * scale)), cv2.LINE_AA)
            cv2.putText(out, label, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), max(1, round(scale)),
                        cv2.LINE_AA)
        return out


def aligned(h: PoseHypothesis, A: np.ndarray) -> PoseHypothesis:
    """The hypothesis in the object frame: rotation R·A, angles recomputed (radians)."""
    R = np.asarray(h.rotation, float) @ A
    a, e, t = rotmat_to_pascal_pose(R)
    return replace(h, rotation=R, azimuth=float(a), elevation=float(e), theta=float(t))

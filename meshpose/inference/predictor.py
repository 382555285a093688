"""The pose estimator: a trained category model, a pose search, and the way from a photo to pose hypotheses.

``PoseEstimator.load(model_dir)`` reads a model folder (``meshpose.inference.model``) and builds the pose grid
once; ``predict(image)`` then locates and crops the object (``meshpose.inference.locate``: a given box or a
segmentation, the fit search) and estimates its pose by render-and-compare against the category mesh
(``search.mode='fast'``: the precomputed grid + gradient refinement of the best distinct poses,
``meshpose.inference.search``; ``'reference'``: the NeMo-style rasterised search, ``meshpose.inference.reference``).
evaluate, ``pipeline predict``, the Python API and the benchmarks all go through this class.

Frames. A hypothesis's ``rotation`` maps the model's frame to the camera of the crop (x_cam = R·X + (0, 0,
−distance)); its angles are the PASCAL3D+ (azimuth, elevation, theta) of that rotation, radians. A
zero-annotation model's frame is the *learned category frame* (the anchor instance's frame: its input camera
sits at azimuth 0, and with orbit calibration the frame is upright), not a data set's object frame: the two differ
by one fixed rotation A. As in the zero-annotation protocol, one annotated image gives it, ``A = R_predᵀ·R_true``
or only its turn about up (:func:`meshpose.metrics.alignment_from_one`); pass it as ``alignment`` and every
hypothesis is returned as ``R·A`` (object frame → camera), with its angles recomputed.

Overlay. :meth:`PoseEstimator.overlay` draws a hypothesis on the *original* image: the frame's axes (x red,
y green, z blue) and the box of the category's mean half-extents (:data:`CATEGORY_HALF_EXTENTS`, the mean of the
procedural shapes of the synthetic world, unit length along y; other categories fall back to the car's). The
crop is a scale + shift, so the crop's camera seen in original pixels is the same pinhole with focal
``f / scale`` and principal point at the crop centre (:meth:`CropInfo.project`); no image is warped back.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from meshpose.arrays import to_numpy
from meshpose.backends.crop import warp_mask, whitened_crops
from meshpose.geometry.pose import rotmat_to_pascal_pose
from meshpose.inference.crop_consensus import consensus_choice
from meshpose.inference.elevation_prior import ElevationPrior
from meshpose.inference.exported import (
    ExportedModel,
    exported_search_settings,
    is_exported_folder,
    load_exported_model,
)
from meshpose.inference.gather import feature_map_scorer, no_grad_for
from meshpose.inference.locate import (
    CROP_FIT,
    FIT_SEARCH,
    Box,
    CropInfo,
    as_rgb,
    check_rotation,
    crop_object,
    locate_object,
)
from meshpose.inference.search import PoseHypothesis
from meshpose.inference.silhouette import hull_box, refined_by_silhouette, rescored_by_silhouette
from schemas.io import ArtifactError
from schemas.model import is_model_folder

if TYPE_CHECKING:       # torch is imported only where a torch model needs it: an exported model runs without it
    from meshpose.inference.grid import PoseGrid
    from meshpose.inference.model import CategoryModel
    from meshpose.metrics import AlignmentKind

__all__ = ["SearchSettings", "PoseEstimator", "Prediction", "Alignment", "PoseHypothesis", "CATEGORY_HALF_EXTENTS",
           "DEFAULT_HALF_EXTENT", "resolve_model_dir", "aligned", "caption", "degree_axis", "check_degree_grid"]

DEFAULT_HALF_EXTENT = (0.25, 0.5, 0.2)
# Mean half-extents (x width, y length, z height) of meshpose.synth.shapes' procedural instances (unit length).
CATEGORY_HALF_EXTENTS: dict[str, tuple[float, float, float]] = {
    "car": (0.22, 0.5, 0.21),
    "bus": (0.13, 0.5, 0.18),
    "aeroplane": (0.41, 0.5, 0.13),
}
# the fits a pose-fitted box crop may take (a hypothesis far off the truth can project its hulls to any size)
POSE_FITTED_FITS = (0.3, 1.2)


def check_degree_grid(v: tuple[float, float, float], limit: float | None = None) -> tuple[float, float, float]:
    """A (low, high, step) degree grid: step > 0, low ≤ high, and |values| ≤ limit when given."""
    low, high, step = v
    if step <= 0:
        raise ValueError(f"(low, high, step) = {tuple(v)}: step must be > 0")
    if low > high:
        raise ValueError(f"(low, high, step) = {tuple(v)}: low must be ≤ high")
    if limit is not None and max(abs(low), abs(high)) > limit:
        raise ValueError(f"(low, high, step) = {tuple(v)}: values must lie within ±{limit}°")
    return v


def degree_axis(spec: tuple[float, float, float]) -> np.ndarray:
    """(low, high, step) degrees → the values low, low + step, …, ≤ high (float64)."""
    low, high, step = spec
    return np.arange(low, high + step / 2, step)


class SearchSettings(BaseModel):
    """How poses are searched (the ``evaluate`` params section inherits these keys and their descriptions)."""

    model_config = ConfigDict(extra="forbid")
    mode: Literal["fast", "reference"] = Field("fast", description="'fast': precomputed pose grid + refinement; "
                                                                   "'reference': NeMo-style rasterised search")
    azimuth_step_deg: float = Field(7.5, gt=0, le=90, description="fast mode: grid azimuth step")
    elevation_deg: tuple[float, float, float] = Field((-60.0, 75.0, 7.5), description="fast mode: (low, high, "
                                                                                      "step) of grid elevations")
    theta_deg: tuple[float, float, float] = Field((-45.0, 45.0, 7.5), description="fast mode: (low, high, step) "
                                                                                  "of grid in-plane rotations")
    top_k: int = Field(3, ge=1, description="hypotheses kept per image")
    refine_steps: int = Field(30, ge=0, description="gradient steps refining each of the top-k")
    background_weight: float = Field(
        0.0, ge=0, description="fast mode: weight of NeMo's clutter score (best match among the clutter features "
                               "kept in training) subtracted from each vertex's similarity; 0 = off")
    reference_steps: int = Field(300, ge=0, description="reference mode: Adam steps after the best of NeMo's 144 "
                                                        "initial poses (NeMo: 300)")
    silhouette_weight: float = Field(
        4.0, ge=0, description="weight of the silhouette term added to each top-k hypothesis's score: the mean IoU "
                               "of the model's carved hulls, posed by it, with the object's mask "
                               "(meshpose.inference.silhouette; a model without category_hull.npz, or an image "
                               "without a mask, is searched without it); 0 = off, the paper's score")
    silhouette_refine_iterations: int = Field(
        4, ge=0, description="crops at the object's own centre and scale (evaluate's known crops, estimate_crops): "
                             "iterations of the pattern search that moves each top-k hypothesis, after the silhouette "
                             "rescoring, on the features' score + silhouette_weight · the silhouette term "
                             "(meshpose.inference.silhouette.refined_by_silhouette; chosen on the validation split, "
                             "BENCHMARKS.md 'a silhouette refinement'); box crops (a box or a segmentation: "
                             "pipeline predict, evaluate.crop=segment) are not refined, they lost with it (except "
                             "the crop box_pose_recrops makes); 0 = off")
    elevation_prior_weight: float = Field(
        3.0, ge=0, description="weight (score per radian) of the elevation prior added to each top-k hypothesis's "
                               "score before the silhouette rescoring, and inside its refinement: minus the angle by "
                               "which the hypothesis's camera lies outside the band of the training photos' "
                               "elevations (meshpose.inference.elevation_prior; chosen on the validation split, "
                               "BENCHMARKS.md 'an elevation prior'; a model without photo_poses.npz is searched "
                               "without it); 0 = off, the paper's score")
    elevation_prior_sigmas: float = Field(
        1.5, gt=0, le=10, description="half-width of the elevation prior's band in standard deviations of the "
                                      "training photos' elevations, about their mean (chosen on two validation "
                                      "splits, the world's and one with its photos drawn at the training photos' "
                                      "elevations: 1 gains more on the first and loses on the second)")
    feature_masks: bool = Field(
        False, description="a crop without a mask (a photo segment rejected: clutter) gets the model's own: its "
                           "foreground head's cells (meshpose.model.foreground_head) seed GrabCut "
                           "(meshpose.inference.feature_mask), so the silhouette term and its refinement run; a "
                           "model without foreground_head.npz is searched without; off = the features alone")
    crop_background: Literal["photo", "white"] = Field(
        "photo", description="what the encoder sees around the object: 'photo' = the crop as it is (the paper, "
                             "NeMo); 'white' = white outside the object's mask (segment's, or the segmentation "
                             "that located it), as segment crops the training photos for the generator and as "
                             "every training view shows its object; a crop without a mask stays as it is")
    box_centre_shifts_px: tuple[float, ...] = Field(
        (-6.0, -3.0, 0.0, 3.0, 6.0),
        description="fast mode, box crops (a given box or a segmentation, not the annotation's camera): after the "
                    "fit search, the crop's centre is also moved by every (du, dv) pair of these shifts "
                    "(virtual-camera pixels; the object's origin need not project to its box's centre) and the crop "
                    "whose best hypothesis scores highest is kept (chosen on the validation split, BENCHMARKS.md "
                    "'a centre search for box crops'); with box_crop_choice='consensus' every pair at every fit, "
                    "the crop kept by the vote; [] = the box's centre only")
    box_crop_choice: Literal["best", "consensus"] = Field(
        "consensus", description="fast mode, box crops: which of the searched crops is kept: 'consensus' = every "
                                 "fit with every centre shift (11 × 5 × 5 crops by default) searched, each crop "
                                 "voting for the pose it found with weight exp((score − best) / "
                                 "box_consensus_temperature), and of the crops that found the winning pose (within "
                                 "box_consensus_radius_deg) the highest-scoring one "
                                 "(meshpose.inference.crop_consensus; chosen on the validation split, BENCHMARKS.md "
                                 "'a consensus of box crops'; about 8 × the crops of 'best'); 'best' = the fit "
                                 "search's highest-scoring crop, then the centre search's at its fit")
    box_consensus_temperature: float = Field(
        0.1, gt=0, description="box_crop_choice='consensus': the score difference over which a crop's vote falls "
                               "by e (the scores are the features' mean similarity + the silhouette and prior "
                               "terms)")
    box_consensus_radius_deg: float = Field(
        15.0, gt=0, le=90, description="box_crop_choice='consensus': crops whose best poses lie within this "
                                       "angle (degrees) vote for each other")
    box_pose_recrops: int = Field(
        0, ge=0, le=5, description="box crops (a box or a segmentation): times the crop is made again where the best "
                                   "hypothesis says the object lies — the box fitted onto the category's hulls "
                                   "projected at that pose (meshpose.inference.silhouette.hull_box), which puts the "
                                   "object's origin at the crop's centre at its own scale, as a known crop does — and "
                                   "searched again there, with the silhouette refinement of known crops; needs "
                                   "hulls; 0 = off (the fit and centre searches only)")

    @field_validator("box_centre_shifts_px")
    @classmethod
    def _finite_shifts(cls, v):
        if not all(np.isfinite(s) and abs(s) <= 64.0 for s in v):
            raise ValueError(f"box_centre_shifts_px must be finite shifts of at most 64 px, got {list(v)}")
        return tuple(float(s) for s in v)

    @field_validator("elevation_deg")
    @classmethod
    def _elevation_grid(cls, v):
        return check_degree_grid(v, limit=90.0)

    @field_validator("theta_deg")
    @classmethod
    def _theta_grid(cls, v):
        return check_degree_grid(v, limit=180.0)

    def grid_axes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The fast mode's (azimuth, elevation, theta) axes in degrees."""
        return (np.arange(0.0, 360.0, self.azimuth_step_deg), degree_axis(self.elevation_deg),
                degree_axis(self.theta_deg))

    @classmethod
    def from_section(cls, section: dict | None) -> SearchSettings:
        """The search keys of a params section (e.g. ``evaluate``), other keys ignored."""
        return cls.model_validate({k: v for k, v in (section or {}).items() if k in cls.model_fields})


@dataclass
class Alignment:
    """The result of :meth:`PoseEstimator.align`: the alignment A (3, 3) float64 (learned frame ← object frame,
    ``R_object = R·A``), the photo's unaligned prediction, and its best hypothesis in the object frame (the
    user's own pose, by construction — its azimuth only for a ``'yaw'`` alignment: draw it to check the angles
    given)."""

    A: np.ndarray
    prediction: Prediction
    aligned: PoseHypothesis


@dataclass
class Prediction:
    """The result of :meth:`PoseEstimator.estimate`: hypotheses (best first), the crop, and the RGB image used."""

    hypotheses: list[PoseHypothesis]
    crop: CropInfo
    image: np.ndarray


def _is_model_folder(path: Path) -> bool:
    return is_model_folder(path) or is_exported_folder(path)


def resolve_model_dir(model_dir: str | Path) -> Path:
    """A model folder (a torch one, or an exported estimator): ``model_dir`` itself, or
    ``model_dir/artifacts/merge`` when given a workspace root."""
    path = Path(model_dir).expanduser()
    if not _is_model_folder(path) and _is_model_folder(path / "artifacts" / "merge"):
        path = path / "artifacts" / "merge"
    if not path.is_dir():
        raise ArtifactError(f"{path}: model folder not found (expected a trained workspace's artifacts/merge)")
    return path


def _category_of(model: CategoryModel | ExportedModel) -> str | None:
    """The model's category: its settings, or the manifest beside a folder written before they recorded it."""
    if model.settings.category or model.folder is None:
        return model.settings.category
    try:
        manifest = json.loads((model.folder / "manifest.json").read_text())
        return str(manifest["config"]["base"]["category"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def caption(h: PoseHypothesis) -> str:
    """The overlay's one-line ASCII caption: angles in whole degrees, the score to three decimals."""
    return (f"az {np.degrees(h.azimuth):.0f} el {np.degrees(h.elevation):.0f} th {np.degrees(h.theta):.0f} "
            f"score {h.score:.3f}")


def aligned(h: PoseHypothesis, A: np.ndarray) -> PoseHypothesis:
    """The hypothesis in the object frame: rotation R·A, angles recomputed (radians)."""
    R = np.asarray(h.rotation, float) @ A
    a, e, t = rotmat_to_pascal_pose(R)
    return replace(h, rotation=R, azimuth=float(a), elevation=float(e), theta=float(t))


class PoseEstimator:
    """Category-level pose of new images with a trained model.

    Use :meth:`load`; then :meth:`predict` (hypotheses), :meth:`estimate` (hypotheses + crop),
    :meth:`estimate_crops` (crops already in the virtual camera) and :meth:`overlay` (a picture).

    ``model`` is a torch :class:`~meshpose.inference.model.CategoryModel` or an exported
    :class:`~meshpose.inference.exported.ExportedModel` (onnxruntime + numpy, fast mode only); the search is the
    same code on both."""

    def __init__(self, model: CategoryModel | ExportedModel, search: SearchSettings | None = None,
                 grid: PoseGrid | None = None,
                 alignment=None, extent: tuple[float, float, float] | None = None,
                 crop_fit: float | tuple[float, ...] | list[float] | None = None):
        self.model = model
        self.search = search or SearchSettings()
        self.camera = model.camera
        self.grid = grid
        if self.search.mode == "fast":
            if self.grid is None:
                self.grid = model.pose_grid(*self.search.grid_axes())
            if (self.grid.image_size, round(self.grid.focal_px, 6), self.grid.distance) != \
                    (self.camera.image_size, round(self.camera.focal_px, 6), self.camera.distance):
                raise ValueError("the PoseGrid was built for another camera than this model's")
        elif isinstance(model, ExportedModel):
            raise ValueError(f"{model.folder}: an exported estimator searches in mode 'fast' only (the reference "
                             f"search rasterises with torch); load the torch model folder for mode "
                             f"{self.search.mode!r}")
        self.features = np.asarray(model.features, np.float32)
        self.clutter = np.asarray(model.clutter, np.float32)
        self.alignment = None if alignment is None else check_rotation(alignment)
        self.prior = ElevationPrior.from_photos(model.photo_rotations, self.search.elevation_prior_weight,
                                                self.search.elevation_prior_sigmas)
        self.category = _category_of(model)
        self.extent = tuple(float(e) for e in (extent or CATEGORY_HALF_EXTENTS.get(self.category or "",
                                                                                    DEFAULT_HALF_EXTENT)))
        if crop_fit is None:
            crop_fit = FIT_SEARCH if self.search.mode == "fast" else CROP_FIT
        fits = tuple(float(f) for f in (crop_fit if isinstance(crop_fit, (tuple, list)) else (crop_fit,)))
        if not fits or not all(0.05 <= f <= 1.5 for f in fits):
            raise ValueError(f"crop_fit must be one or more values in [0.05, 1.5], got {crop_fit}")
        self.crop_fits = fits

    @property
    def mode(self) -> str:
        return self.search.mode

    @property
    def model_dir(self) -> Path | None:
        return self.model.folder

    @classmethod
    def load(cls, model_dir: str | Path, search: SearchSettings | None = None, *,
             mode: Literal["fast", "reference"] | None = None, grid=None, refine_steps: int | None = None,
             alignment=None, device: str = "cpu", extent: tuple[float, float, float] | None = None,
             crop_fit: float | tuple[float, ...] | list[float] | None = None) -> PoseEstimator:
        """Read a trained model and build the pose grid once.

        Args:
            model_dir: a model folder (``artifacts/merge``, ``artifacts/upper_bound``, …: encoder.pt,
                category_mesh.npz), a workspace root holding ``artifacts/merge``, or an exported estimator
                (``pipeline export estimator``: run with onnxruntime and numpy, torch not imported; fast mode,
                with the exported grid's axes).
            search: how poses are searched (default: an exported folder's recorded settings, else
                :class:`SearchSettings`: evaluate's defaults); ``mode`` and ``refine_steps`` override its fields.
            grid: fast mode's poses instead of the search settings' axes: a (azimuth_deg, elevation_deg,
                theta_deg) triple of 1-D degree sequences, or a prebuilt :class:`PoseGrid` for this model's camera.
            alignment: optional 3×3 rotation A (learned frame ← object frame, ``R_object = R·A``).
            device: 'cpu', 'cuda', 'auto' (a torch model; an exported one runs on onnxruntime's best provider).
            extent: half-extents of the overlay box; default from the model's category.
            crop_fit: the box's long side as a fraction of the virtual image: one value, or several to try
                (the crop whose best hypothesis scores highest wins); None → ``FIT_SEARCH`` in fast mode,
                ``CROP_FIT`` in reference mode.
        """
        folder = resolve_model_dir(model_dir)
        if search is None:
            exported = exported_search_settings(folder)
            search = SearchSettings() if exported is None else SearchSettings.model_validate(exported)
        overrides = {k: v for k, v in (("mode", mode), ("refine_steps", refine_steps)) if v is not None}
        if overrides:
            search = SearchSettings.model_validate(search.model_dump() | overrides)
        if is_exported_folder(folder):
            model = load_exported_model(folder)
        else:
            from meshpose.inference.model import load_category_model
            from meshpose.model.trainer import resolve_device

            model = load_category_model(folder, device=resolve_device(device))
        pose_grid = None
        if search.mode == "fast" and grid is not None:
            if hasattr(grid, "search_tables"):
                pose_grid = grid
            else:
                if len(grid) != 3:
                    raise ValueError("grid must be a PoseGrid or (azimuth_deg, elevation_deg, theta_deg)")
                pose_grid = model.pose_grid(*grid)
        return cls(model, search, pose_grid, alignment=alignment, extent=extent, crop_fit=crop_fit)

    # -------------------------------------------------------------------------------------------- predict
    def predict(self, image, box: Box | None = None, top_k: int = 3, alignment=None) -> list[PoseHypothesis]:
        """Top-k pose hypotheses of the object in ``image``, best (highest score) first.

        Args:
            image: (H, W, 3) uint8 RGB array (or gray / RGBA) or an image file path.
            box: optional (x0, y0, x1, y1) object box in the image's pixels; located by segmentation otherwise.
            top_k: at most this many distinct hypotheses (fewer when refined grid modes converge onto the same
                pose; reference mode returns one).
            alignment: 3×3 rotation overriding the one given at construction (``R_object = R·A``).
        Returns:
            list of :class:`PoseHypothesis` (rotation (3, 3) float64 frame → camera; azimuth, elevation, theta
            radians; score, higher is better).
        """
        return self.estimate(image, box, top_k, alignment).hypotheses

    def estimate(self, image, box: Box | None = None, top_k: int = 3, alignment=None,
                 object_mask: np.ndarray | None = None) -> Prediction:
        """As :meth:`predict`, also returning the crop (for :meth:`overlay`) and the RGB image used.

        The silhouette term uses the segmentation's mask when the object is located here, else ``object_mask``
        ((H, W) bool in the image's pixels after any downscale) when given; with a box and no mask it is off.

        A path's image may have been downscaled on reading (sides over 4096 px): ``box`` is given in the file's
        pixels and scaled accordingly; the returned crop and image are in the downscaled pixels."""
        if top_k < 1:
            raise ValueError(f"top_k must be ≥ 1, got {top_k}")
        rgb, downscale = as_rgb(image)
        if box is not None and downscale != 1.0:
            box = tuple(float(b) * downscale for b in box)
        box_px, located_by, mask = locate_object(rgb, box)
        if mask is None and object_mask is not None:
            mask = np.asarray(object_mask, bool)
            if mask.shape != rgb.shape[:2]:
                raise ValueError(f"object_mask is {mask.shape}, the image {rgb.shape[:2]}")
        shifts = self.search.box_centre_shifts_px if self.search.mode == "fast" else ()  # as the fit search
        if self.search.box_crop_choice == "consensus" and self.search.mode == "fast":
            steps = sorted({0.0, *shifts})
            tries = [(f, (du, dv)) for f in self.crop_fits for du in steps for dv in steps]
            fit, transform, hyps = self._consensus_crop(rgb, box_px, mask, tries, top_k)
        else:
            fit, transform, hyps = self._best_crop(rgb, box_px, mask, [(f, (0.0, 0.0)) for f in self.crop_fits],
                                                   top_k)
            tries = [(fit, (du, dv)) for du in shifts for dv in shifts if (du, dv) != (0.0, 0.0)]
            if tries:
                _, shifted, shifted_hyps = self._best_crop(rgb, box_px, mask, tries, top_k)
                if shifted_hyps and (not hyps or shifted_hyps[0].score > hyps[0].score):
                    transform, hyps = shifted, shifted_hyps
        for _ in range(self.search.box_pose_recrops if self.model.hulls else 0):
            fitted = self._pose_fitted(hyps[0].rotation, box_px) if hyps else None
            if fitted is None:
                break
            fit, transform, hyps = self._best_crop(rgb, box_px, mask, [fitted], top_k, refine=True)
        info = CropInfo(box_px, located_by, transform, self.camera, rgb.shape[:2], mask, fit=fit)
        A = self.alignment if alignment is None else check_rotation(alignment)
        if A is not None:
            hyps = [aligned(h, A) for h in hyps]
        return Prediction(hyps, info, rgb)

    def _best_crop(self, rgb: np.ndarray, box_px: Box, mask: np.ndarray | None,
                   tries: list[tuple[float, tuple[float, float]]], top_k: int, refine: bool = False):
        """Of the crops of ``box_px`` made with each (fit, centre shift in crop pixels) of ``tries``, the one whose
        best hypothesis scores highest: (its fit, its original → crop transform, its hypotheses). The silhouette
        refinement is left out unless ``refine``: a box crop's centre and scale are guesses, and the hulls' outline
        fitted to a mask a few pixels off tilts the pose (BENCHMARKS.md, "a silhouette refinement": box crops lose
        with it); a pose-fitted crop (``box_pose_recrops``) is refined."""
        transforms, per_crop = self.searched_crops(rgb, box_px, mask, tries, top_k, refine)
        best = max(range(len(per_crop)), key=lambda i: per_crop[i][0].score if per_crop[i] else -np.inf)
        return tries[best][0], transforms[best], per_crop[best]

    def _consensus_crop(self, rgb: np.ndarray, box_px: Box, mask: np.ndarray | None,
                        tries: list[tuple[float, tuple[float, float]]], top_k: int):
        """As :meth:`_best_crop`, the crop kept by :func:`consensus_choice` (the pose most crops found, weighted by
        their scores) instead of the highest score."""
        transforms, per_crop = self.searched_crops(rgb, box_px, mask, tries, top_k, refine=False)
        found = [i for i, hyps in enumerate(per_crop) if hyps]
        if not found:
            return tries[0][0], transforms[0], per_crop[0]
        pick = found[consensus_choice(np.stack([per_crop[i][0].rotation for i in found]),
                                      np.array([per_crop[i][0].score for i in found]),
                                      self.search.box_consensus_temperature, self.search.box_consensus_radius_deg)]
        return tries[pick][0], transforms[pick], per_crop[pick]

    def searched_crops(self, rgb: np.ndarray, box_px: Box, mask: np.ndarray | None,
                        tries: list[tuple[float, tuple[float, float]]], top_k: int, refine: bool):
        """The crops of ``box_px`` (original pixels of the (H, W, 3) uint8 ``rgb``) made with each (fit, centre shift in
        crop pixels) of ``tries``, each searched as :meth:`estimate_crops` searches (``mask``: (H, W) bool, warped
        into each crop): (their original → crop transforms, their hypotheses, best first)."""
        candidates = [crop_object(rgb, box_px, self.camera, fit, shift) for fit, shift in tries]
        crop_masks = None if mask is None else \
            np.stack([warp_mask(mask, transform, self.camera.image_size) for _, transform in candidates])
        per_crop = self.estimate_crops(np.stack([crop for crop, _ in candidates]), top_k, crop_masks, refine=refine)
        return [transform for _, transform in candidates], per_crop

    def _pose_fitted(self, rotation: np.ndarray, box_px: Box) -> tuple[float, tuple[float, float]] | None:
        """The (fit, centre shift) of :func:`crop_object` that lays ``box_px`` (the object's box in the photo) onto
        the box the hulls project to at ``rotation`` (:func:`hull_box`): its centre onto theirs, its size onto
        theirs in the geometric mean of width and height; None when the hulls project to no box."""
        target = hull_box(self.model.hulls, rotation, self.camera)
        if target is None:
            return None
        u0, v0, u1, v1 = target
        x0, y0, x1, y1 = box_px
        scale = float(np.sqrt(max(u1 - u0, 1.0) * max(v1 - v0, 1.0) / (max(x1 - x0, 1.0) * max(y1 - y0, 1.0))))
        S = self.camera.image_size
        fit = float(np.clip(scale * max(x1 - x0, y1 - y0) / S, *POSE_FITTED_FITS))
        return fit, (S / 2.0 - (u0 + u1) / 2.0, S / 2.0 - (v0 + v1) / 2.0)

    def align(self, image, azimuth_deg: float, elevation_deg: float, theta_deg: float, box: Box | None = None,
              kind: AlignmentKind | None = None) -> Alignment:
        """The alignment of the learned frame to an object frame from one photo the user annotated.

        As the zero-annotation protocol does with its one annotated image
        (:func:`meshpose.metrics.alignment_from_one`): the photo's best hypothesis R (learned frame → camera) and
        the given pose R_true (object frame → camera, PASCAL3D+ angles in degrees: azimuth, elevation, in-plane
        theta) give A = Rᵀ·R_true; ``kind='yaw'``: only its turn about up, so the photo's own elevation and roll
        errors do not tilt every later prediction (None: ``meshpose.metrics.DEFAULT_ALIGNMENT_KIND``). Pass A as
        ``alignment`` (or ``pipeline predict --alignment``) and every prediction comes in the object frame.
        ``image``, ``box``: as :meth:`estimate`."""
        from meshpose.geometry.pose import pascal_pose_to_rotmat
        from meshpose.metrics import DEFAULT_ALIGNMENT_KIND, alignment_from_one

        pred = self.estimate(image, box, top_k=1, alignment=np.eye(3))
        if not pred.hypotheses:
            raise ValueError("no pose hypothesis for the photo")
        best = pred.hypotheses[0]
        R_true = pascal_pose_to_rotmat(*np.radians([azimuth_deg, elevation_deg, theta_deg]))
        A = check_rotation(alignment_from_one(best.rotation, R_true, kind or DEFAULT_ALIGNMENT_KIND))
        return Alignment(A, pred, aligned(best, A))

    def estimate_crops(self, crops: np.ndarray, top_k: int | None = None, masks=None, refine: bool = True
                       ) -> list[list[PoseHypothesis]]:
        """Hypotheses (the model's frame, best first) for (N, S, S, 3) uint8 crops already in the virtual camera;
        ``top_k`` defaults to the search settings'. masks: optional N (S, S) bool object masks in the crops (None
        entries allowed) for the silhouette term and, with ``crop_background='white'``, the crops' whitening; with
        ``feature_masks`` a None entry is filled from the model's foreground head (``ForegroundHead.mask``; the
        crop is not whitened with it); refine: as :meth:`estimate_maps`."""
        top_k = self.search.top_k if top_k is None else int(top_k)
        crops = np.asarray(crops)
        S = self.camera.image_size
        if crops.ndim != 4 or crops.shape[1:] != (S, S, 3):
            raise ValueError(f"crops must be (N, {S}, {S}, 3) uint8, got {crops.shape}")
        if self.search.crop_background == "white" and masks is not None:
            crops = whitened_crops(crops, masks)
        maps, head = self.model.feature_maps(crops), self.model.foreground_head
        if self.search.feature_masks and head is not None:
            masks = [head.mask(f, c) if m is None else m for f, c, m in zip(maps, crops, masks or [None] * len(crops),
                                                                            strict=True)]
        return self.estimate_maps(maps, top_k, masks, refine)

    def estimate_maps(self, maps, top_k: int | None = None, masks=None, refine: bool = True
                      ) -> list[list[PoseHypothesis]]:
        """Hypotheses (best first) for (N, d, h, w) feature maps the encoder already computed (torch or numpy);
        masks: as :meth:`estimate_crops`; ``refine=False`` leaves out the silhouette refinement
        (``silhouette_refine_iterations``)."""
        top_k = self.search.top_k if top_k is None else int(top_k)
        masks = [None] * len(maps) if masks is None else list(masks)
        if len(masks) != len(maps):
            raise ValueError(f"{len(masks)} masks for {len(maps)} images")
        out = []
        for fmap, mask in zip(maps, masks, strict=True):
            hyps = rescored_by_silhouette(self._with_prior(self._search(fmap, top_k)), self.model.hulls,
                                          mask, self.camera, self.search.silhouette_weight)
            out.append(self._refined(hyps, fmap, mask) if refine else hyps)
        return out

    def _with_prior(self, hypotheses: list[PoseHypothesis]) -> list[PoseHypothesis]:
        """The search's hypotheses, best first, with the elevation prior added to their scores (when it is on)."""
        if self.prior is not None and hypotheses:
            prior = self.prior(np.stack([h.rotation for h in hypotheses]))
            hypotheses = [replace(h, score=float(h.score + p)) for h, p in zip(hypotheses, prior, strict=True)]
        return sorted(hypotheses, key=lambda h: -h.score)

    def _refined(self, hypotheses: list[PoseHypothesis], fmap, mask) -> list[PoseHypothesis]:
        """The rescored hypotheses moved by :func:`refined_by_silhouette` (when ``silhouette_refine_iterations``)
        on the features' score + the elevation prior (when on) + the silhouette term."""
        if self.search.silhouette_refine_iterations <= 0 or mask is None:
            return hypotheses
        with no_grad_for(fmap):
            scorer = feature_map_scorer(fmap, self.model.vertices, self.features, self.camera, self.search_clutter,
                                        self.search.background_weight)
            prior = self.prior
            score = scorer if prior is None else (lambda R: to_numpy(scorer(R)) + prior(R))
            return refined_by_silhouette(hypotheses, score, self.model.hulls, mask, self.camera,
                                         self.search.silhouette_weight, self.search.silhouette_refine_iterations)

    @property
    def search_clutter(self) -> np.ndarray | None:
        """(C, d) float32 clutter features the fast search's score subtracts (weighted by
        ``search.background_weight``), or None when that term is off or the model has no clutter bank."""
        return self.clutter if self.search.background_weight > 0 and len(self.clutter) else None

    def _search(self, fmap, top_k: int) -> list[PoseHypothesis]:
        if self.search.mode == "fast":
            from meshpose.inference.search import estimate_pose

            return estimate_pose(fmap, self.model.vertices, self.features, self.camera, self.grid, top_k=top_k,
                                 refine_steps=self.search.refine_steps, clutter_features=self.search_clutter,
                                 background_weight=self.search.background_weight)
        import torch

        from meshpose.inference.reference import estimate_pose_reference

        features = torch.as_tensor(self.features, device=fmap.device)
        return estimate_pose_reference(fmap, self.model.vertices, self.model.faces, features, self.camera,
                                       steps=self.search.reference_steps)[:top_k]

    # -------------------------------------------------------------------------------------------- overlay
    def overlay(self, image, hypothesis: PoseHypothesis, crop_info: CropInfo | None = None, label: str | None = None
                ) -> np.ndarray:
        """(H, W, 3) uint8 RGB copy of ``image`` with ``hypothesis`` drawn in the original image's pixels: the
        frame's axes (x red, y green, z blue) and the box of half-extents ``self.extent``.

        ``crop_info``: from :meth:`estimate` (``Prediction.crop``); None → estimated again (the crop depends on
        the fit the estimate chooses).
        ``label``: text written at the top left (default :func:`caption`: angles in degrees and the score as
        ``pipeline predict`` prints it; '' for none)."""
        from meshpose.viz import draw_caption, draw_pose_axes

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
            label = caption(hypothesis)
        return draw_caption(out, label) if label else out

"""An exported estimator: a trained category model that runs with onnxruntime and numpy alone.

``export_estimator(model_dir, target)`` (needs torch) writes the folder of :mod:`schemas.estimator`: the encoder
as ONNX with a dynamic batch, the category mesh, the fast search's pose grid and its image-independent tables
(built for the encoder's feature-map size), and a manifest. ``load_exported_model(target)`` reads it back as an
:class:`ExportedModel` without importing torch; :class:`~meshpose.inference.predictor.PoseEstimator` runs it
like a torch model (``PoseEstimator.load`` recognises the folder), in the fast search mode only — the reference
search rasterises with torch.

The search is the same code on both (``meshpose.inference.search`` runs in the feature map's array library), so
the exported model differs from the torch one only by the encoder's float rounding under onnxruntime.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path

import numpy as np

from meshpose.backends.onnx_export import DYNAMO_MIN_OPSET, export_onnx, written_opset
from meshpose.inference.feature_mask import ForegroundHead, foreground_head_of
from meshpose.inference.search import COARSE_STEP_DEG, COARSE_VERTICES, SearchTables
from meshpose.model.camera import VirtualCamera
from schemas.estimator import (
    ENCODER_ONNX,
    ESTIMATOR_MANIFEST,
    POSE_GRID_FILE,
    POSE_GRID_NPZ,
    EstimatorManifest,
    SearchTablesInfo,
)
from schemas.io import ArtifactError, atomic_path, atomic_write_text
from schemas.merge import read_category_hull, read_category_mesh, read_photo_poses, write_category_mesh
from schemas.model import HULL_FILE, MESH_FILE, PHOTO_POSES_FILE, ModelSettings, write_optional_files
from schemas.npz import read_npz, write_npz

__all__ = ["StoredGrid", "OnnxEncoder", "ExportedModel", "export_estimator", "load_exported_model",
           "is_exported_folder", "exported_search_settings"]

_INPUT = "float32 (N, 3, S, S) RGB in [0, 1] (uint8 / 255), N dynamic"
_NORMALISATION = "(x − ImageNet mean) / ImageNet std per channel, inside the graph"
_FEATURE_BATCH = 16


def is_exported_folder(folder: Path) -> bool:
    """Whether ``folder`` holds an exported estimator (its manifest)."""
    return (Path(folder) / ESTIMATOR_MANIFEST).is_file()


def exported_search_settings(folder: Path) -> dict | None:
    """The search settings an exported folder's grid was built from (a SearchSettings dict), None when
    ``folder`` is not an exported estimator."""
    return _read_manifest(Path(folder)).search if is_exported_folder(folder) else None


def _read_manifest(folder: Path) -> EstimatorManifest:
    path = folder / ESTIMATOR_MANIFEST
    try:
        return EstimatorManifest.model_validate_json(path.read_text())
    except (OSError, ValueError) as exc:
        raise ArtifactError(f"{path}: not a valid estimator manifest ({exc})") from exc


@dataclass
class StoredGrid:
    """The fast search's pose grid as stored in an exported folder: the poses and their search tables (numpy).

    Attributes:
        angles: (P, 3) float64 radians (azimuth, elevation, theta); rotations: (P, 3, 3) float64 mesh → camera.
        axes_deg: the (azimuth, elevation, theta) degree axes of the Cartesian grid.
        image_size, focal_px, distance: the camera it was built for.
        tables: the :class:`SearchTables` for (tables.h, tables.w) feature maps, built with ``coarse_step_deg``
            and ``coarse_vertices``.
    """

    angles: np.ndarray
    rotations: np.ndarray
    axes_deg: tuple[np.ndarray, np.ndarray, np.ndarray]
    image_size: int
    focal_px: float
    distance: float
    tables: SearchTables
    coarse_step_deg: float
    coarse_vertices: int

    @property
    def num_poses(self) -> int:
        return self.angles.shape[0]

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(len(x) for x in self.axes_deg)

    def search_tables(self, vertices, feature_hw, device=None, coarse_step_deg: float = COARSE_STEP_DEG,
                      coarse_vertices: int = COARSE_VERTICES) -> SearchTables:
        """The stored tables (numpy; ``device`` is ignored); ValueError when asked for other settings."""
        t = self.tables
        asked = (int(feature_hw[0]), int(feature_hw[1]), float(coarse_step_deg), int(coarse_vertices))
        if asked != (t.h, t.w, float(self.coarse_step_deg), int(self.coarse_vertices)):
            raise ValueError(f"the exported search tables were built for (h, w, coarse step, coarse vertices) = "
                             f"{(t.h, t.w, self.coarse_step_deg, self.coarse_vertices)}, asked for {asked}")
        if len(vertices) != len(t.vertices):
            raise ValueError(f"the exported tables were built for {len(t.vertices)} vertices, got {len(vertices)}")
        return t


class OnnxEncoder:
    """The exported encoder Φ: (N, S, S, 3) uint8 RGB crops → (N, d, h, w) float32 unit feature maps."""

    def __init__(self, path: Path, image_size: int, providers=None):
        from meshpose.backends.onnx_session import open_onnx_session

        self.path = Path(path)
        self.image_size = int(image_size)
        self.session = open_onnx_session(self.path, {"images": 4}, {"features": 4}, providers=providers)

    def __call__(self, crops: np.ndarray, batch_size: int = _FEATURE_BATCH) -> np.ndarray:
        crops = np.asarray(crops)
        S = self.image_size
        if crops.ndim != 4 or crops.shape[1:] != (S, S, 3):
            raise ValueError(f"crops must be (N, {S}, {S}, 3) uint8, got {crops.shape}")
        out = []
        for i in range(0, len(crops), batch_size):
            x = np.ascontiguousarray(crops[i:i + batch_size].transpose(0, 3, 1, 2), dtype=np.float32) / 255.0
            out.append(self.session.run(["features"], {"images": x})[0])
        return np.concatenate(out) if out else np.zeros((0, 0, 0, 0), np.float32)


@dataclass
class ExportedModel:
    """An exported estimator read back: the interface :class:`~meshpose.inference.model.CategoryModel` offers
    the predictor, without torch.

    Attributes:
        encoder: the :class:`OnnxEncoder`; settings: how the model was trained (camera, category, frame).
        vertices (K, 3) float32, faces (F, 3) int64, features (K, d) float32 unit rows, clutter (C, d) float32:
            the category mesh. grid: the stored :class:`StoredGrid`. manifest: the folder's manifest.
        hulls: the instances' hulls (H arrays (P_i, 3) float32, the model's frame) for the silhouette term, or None.
        photo_rotations: (M, 3, 3) float64 the training photos' cameras for the elevation prior, or None.
        foreground_head: the model's :class:`~meshpose.inference.feature_mask.ForegroundHead`, or None.
    """

    encoder: OnnxEncoder
    settings: ModelSettings
    vertices: np.ndarray
    faces: np.ndarray
    features: np.ndarray
    clutter: np.ndarray
    grid: StoredGrid
    manifest: EstimatorManifest
    folder: Path | None = None
    device: str = field(default="cpu")
    hulls: list[np.ndarray] | None = None
    photo_rotations: np.ndarray | None = None
    foreground_head: ForegroundHead | None = None

    @property
    def camera(self) -> VirtualCamera:
        s = self.settings
        return VirtualCamera(image_size=s.image_size, focal_px=s.focal_px, distance=s.distance,
                             feature_stride=s.stride)

    def feature_maps(self, crops: np.ndarray) -> np.ndarray:
        """(N, S, S, 3) uint8 crops → (N, d, h, w) float32 numpy."""
        return self.encoder(crops)

    def pose_grid(self, azimuth_deg, elevation_deg, theta_deg) -> StoredGrid:
        """The stored grid, when it has these axes (degrees); ValueError otherwise (rebuilding the tables needs
        torch: export again with the new search settings)."""
        asked = [np.asarray(a, float) for a in (azimuth_deg, elevation_deg, theta_deg)]
        same = all(a.shape == b.shape and np.allclose(a, b) for a, b in zip(asked, self.grid.axes_deg, strict=True))
        if not same:
            raise ValueError(f"{self.folder}: the exported pose grid has other axes than the search settings ask "
                             f"for (exported with {self.manifest.search}); export again with those settings")
        return self.grid


def load_exported_model(folder: str | Path, providers=None) -> ExportedModel:
    """Read an exported folder (no torch import); raises ArtifactError naming the file that is missing or wrong."""
    folder = Path(folder)
    manifest = _read_manifest(folder)
    s = manifest.settings
    mesh = read_category_mesh(folder / MESH_FILE, s.d)
    g = read_npz(folder / POSE_GRID_FILE, POSE_GRID_NPZ)
    if len(g["vertices"]) != len(mesh["vertices"]):
        raise ArtifactError(f"{folder / POSE_GRID_FILE}: tables for {len(g['vertices'])} vertices, the mesh has "
                            f"{len(mesh['vertices'])}")
    t = manifest.tables
    tables = SearchTables(t.h, t.w, g["coarse_index"], g["coarse_cells"], g["coarse_count"],
                          g["coarse_vertex_index"], g["stride"], g["neighbour_offsets"],
                          None if t.coarse_shape is None else tuple(t.coarse_shape), t.azimuth_wraps,
                          t.coarse_step_rad, g["vertices"], g["normals"])
    grid = StoredGrid(g["angles"], g["rotations"], (g["azimuth_deg"], g["elevation_deg"], g["theta_deg"]),
                      s.image_size, s.focal_px, s.distance, tables, t.coarse_step_deg, t.coarse_vertices)
    encoder = OnnxEncoder(folder / ENCODER_ONNX, s.image_size, providers)
    return ExportedModel(encoder, s, mesh["vertices"], mesh["faces"], mesh["features"], mesh["clutter"], grid,
                         manifest, folder, hulls=read_category_hull(folder / HULL_FILE, missing_ok=True),
                         photo_rotations=read_photo_poses(folder / PHOTO_POSES_FILE, missing_ok=True),
                         foreground_head=foreground_head_of(folder, s.d))


def export_estimator(model_dir: str | Path, target: str | Path, search=None, opset: int = DYNAMO_MIN_OPSET) -> Path:
    """Export a trained model folder (``artifacts/merge``, ``artifacts/upper_bound``, …) to ``target``.

    Args:
        model_dir: a model folder (encoder.pt, category_mesh.npz) or a workspace root holding artifacts/merge.
        target: the folder to write (created; its four files replaced, and ``category_hull.npz`` / ``photo_poses.npz``
            / ``foreground_head.npz`` when the model has hulls / training photos' poses / a foreground head).
        search: the :class:`~meshpose.inference.predictor.SearchSettings` whose pose grid is stored (default:
            evaluate's defaults); the exported model searches with this grid only.
        opset: the ONNX opset of encoder.onnx (:func:`meshpose.backends.onnx_export.export_onnx`: torch's dynamo
            exporter when onnxscript is installed, else TorchScript; the manifest says which).
    Returns:
        the manifest's path.
    """
    import torch

    from meshpose.inference.model import load_category_model
    from meshpose.inference.predictor import SearchSettings, resolve_model_dir

    source = resolve_model_dir(model_dir)
    search = search or SearchSettings()
    model = load_category_model(source, device="cpu")
    target = Path(target)
    target.mkdir(parents=True, exist_ok=True)
    S = model.settings.image_size
    dummy = torch.rand(2, 3, S, S, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        h, w = model.encoder(dummy).shape[-2:]
    with atomic_path(target / ENCODER_ONNX) as tmp:
        exporter = export_onnx(model.encoder, (dummy,), tmp, ["images"], ["features"],
                               {"images": {0: "batch"}, "features": {0: "batch"}}, opset)
    grid = model.pose_grid(*search.grid_axes())
    tables = grid.search_tables(model.vertices, (int(h), int(w)), "numpy", COARSE_STEP_DEG, COARSE_VERTICES)
    arrays = {k: getattr(tables, k) for k in SearchTables.ARRAYS}      # numpy already; write_npz checks dtypes
    az, el, th = grid.axes_deg
    write_npz(target / POSE_GRID_FILE, {"angles": grid.angles, "rotations": grid.rotations, "azimuth_deg": az,
                                        "elevation_deg": el, "theta_deg": th, **arrays}, POSE_GRID_NPZ)
    write_category_mesh(target / MESH_FILE, model.vertices, model.faces, model.features, model.clutter)
    head = model.foreground_head
    write_optional_files(target, model.hulls, model.photo_rotations,
                         None if head is None else (head.weight, head.bias))
    manifest = EstimatorManifest(
        versions={"meshpose": _version("meshpose"), "torch": torch.__version__,
                  "onnx_opset": str(written_opset(opset, exporter))},
        exporter=exporter, category=model.settings.category,
        frame=model.settings.frame, settings=model.settings, input=_INPUT, normalisation=_NORMALISATION,
        search=search.model_dump(mode="json"),
        tables=SearchTablesInfo(h=tables.h, w=tables.w, coarse_shape=tables.coarse_shape,
                                azimuth_wraps=tables.azimuth_wraps, coarse_step_rad=tables.coarse_step_rad,
                                coarse_step_deg=COARSE_STEP_DEG, coarse_vertices=COARSE_VERTICES),
        source=str(source))
    atomic_write_text(target / ESTIMATOR_MANIFEST, json.dumps(manifest.model_dump(mode="json"), indent=2) + "\n")
    return target / ESTIMATOR_MANIFEST


def _version(package: str) -> str:
    try:
        return metadata.version(package)
    except metadata.PackageNotFoundError:
        return "unknown"

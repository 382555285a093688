"""The pose grid of the fast search: image-independent projections of the mesh at every pose of a grid.

The camera is the shared virtual camera (``meshpose.model.camera.VirtualCamera``, any object with
``image_size``, ``focal_px``, ``distance``, or a tuple (image_size, focal_px, distance)): ``x_cam = R·X +
(0, 0, −distance)``, principal point (S/2, S/2), the PASCAL3D+ projection of
``meshpose.geometry.torch_pose.project_centred_t``. Pixel uv ↦ grid coordinate ``2·uv/S − 1``
(align_corners=False): the feature map covers the image exactly, whatever its stride.

Visibility: the icosphere is convex, so a vertex is visible iff it is front-facing (its outward normal v/‖v‖
points towards the camera centre) and projects inside the image. Angles are radians in code, degrees only in
the grid's axes.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from meshpose.geometry.proxy import proxy_normals
from meshpose.geometry.so3 import pascal_pose_grid
from meshpose.geometry.torch_pose import project_centred_t
from meshpose.inference.gather import camera_params
from meshpose.inference.search import COARSE_STEP_DEG, COARSE_VERTICES, SearchTables

__all__ = ["default_grid_degrees", "project_vertices", "PoseGrid"]


def default_grid_degrees() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The default search grid (degrees): azimuth 0..355 step 5 (72), elevation −30..90 step 10 (13),
    theta −30..30 step 5 (13) — 12,168 poses."""
    return np.arange(0.0, 360.0, 5.0), np.arange(-30.0, 90.0 + 1e-9, 10.0), np.arange(-30.0, 30.0 + 1e-9, 5.0)


def project_vertices(vertices: torch.Tensor, rotations: torch.Tensor, image_size: int, focal_px: float,
                     distance: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Project mesh vertices for a batch of rotations; differentiable in ``rotations``.

    Args:
        vertices: (K, 3) float, mesh frame, centred icosphere (object units).
        rotations: (B, 3, 3) float, mesh frame → camera.
        image_size, focal_px, distance: the virtual camera (px, px, object units).
    Returns:
        grid: (B, K, 2) ``grid_sample`` coordinates ``2·uv/S − 1`` (x = column, y = row);
        visible: (B, K) bool, front-facing and inside the image (not differentiable).
    """
    V = vertices.to(rotations.dtype)
    uv, _ = project_centred_t(V, rotations, focal_px, distance, image_size)
    grid = 2.0 * uv / image_size - 1.0
    with torch.no_grad():
        # front-facing ⇔ the outward normal n points at the camera centre: (R·n)·(0, 0, D) > n·V
        unit = proxy_normals(V)
        normals_z = torch.einsum("bj,kj->bk", rotations[..., 2, :], unit)
        front = normals_z * distance > (unit * V).sum(-1)
        inside = (grid > -1.0).all(-1) & (grid < 1.0).all(-1)
    return grid, front & inside


@dataclass
class PoseGrid:
    """Image-independent projections of the mesh at every pose of a grid.

    Attributes:
        angles: (P, 3) float64 radians [azimuth, elevation, theta] (azimuth-major order of ``pascal_pose_grid``).
        rotations: (P, 3, 3) float64 mesh frame → camera.
        grid_kp: (K, P, 2) float32 grid_sample coordinates, vertex-major (the layout ``grid_sample`` wants with the
            K similarity maps as its batch); ``grid`` gives the (P, K, 2) view.
        visible_kp: (K, P) bool; ``visible`` gives the (P, K) view.
        image_size, focal_px, distance: the camera they were built for.
        axes_deg: the (azimuth, elevation, theta) degree axes of a Cartesian grid (``build``), None otherwise;
            the coarse-to-fine search uses them to take sub-grids and neighbourhoods.
    """

    angles: np.ndarray
    rotations: np.ndarray
    grid_kp: torch.Tensor
    visible_kp: torch.Tensor
    image_size: int
    focal_px: float
    distance: float
    axes_deg: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
    _tables: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def grid(self) -> torch.Tensor:
        """(P, K, 2) projected vertices in grid_sample coordinates (a transposed view)."""
        return self.grid_kp.transpose(0, 1)

    @property
    def visible(self) -> torch.Tensor:
        """(P, K) bool visibility (a transposed view)."""
        return self.visible_kp.transpose(0, 1)

    @property
    def num_poses(self) -> int:
        return self.angles.shape[0]

    @property
    def shape(self) -> tuple[int, int, int] | None:
        """(n_azimuth, n_elevation, n_theta) of a Cartesian grid, None when unknown."""
        if self.axes_deg is None:
            return None
        return tuple(len(x) for x in self.axes_deg)

    @classmethod
    def build(cls, vertices, camera, azimuth_deg=None, elevation_deg=None, theta_deg=None, device=None,
              chunk_size: int = 2048) -> PoseGrid:
        """Project ``vertices`` at every pose of the Cartesian grid (degrees; defaults: ``default_grid_degrees``).

        Args:
            vertices: (K, 3) icosphere, mesh frame. camera: VirtualCamera-like or (S, focal_px, distance).
            azimuth_deg, elevation_deg, theta_deg: 1-D sequences of degrees.
            device: where the tables live (default: the vertices' device, CPU for numpy).
        """
        defaults = default_grid_degrees()
        axes = [np.asarray(defaults[i] if a is None else a, float).reshape(-1)
                for i, a in enumerate((azimuth_deg, elevation_deg, theta_deg))]
        angles, rotations = pascal_pose_grid(*axes)
        size, focal, distance = camera_params(camera)
        V = torch.as_tensor(np.asarray(vertices) if not isinstance(vertices, torch.Tensor) else vertices,
                            dtype=torch.float32)
        V = V.to(device if device is not None else V.device)
        grids, vis = [], []
        for start in range(0, len(rotations), chunk_size):
            R = torch.as_tensor(rotations[start:start + chunk_size], dtype=torch.float32, device=V.device)
            g, v = project_vertices(V, R, size, focal, distance)
            grids.append(g)
            vis.append(v)
        grid_kp = torch.cat(grids).transpose(0, 1).contiguous()
        visible_kp = torch.cat(vis).transpose(0, 1).contiguous()
        return cls(angles, rotations, grid_kp, visible_kp, size, focal, distance, tuple(axes))

    def save(self, path) -> None:
        """Write the grid to an ``.npz`` (no pickles) for reuse across runs."""
        extra = {} if self.axes_deg is None else {f"axis_{i}": np.asarray(x) for i, x in enumerate(self.axes_deg)}
        np.savez(path, angles=self.angles, rotations=self.rotations, grid_kp=self.grid_kp.cpu().numpy(),
                 visible_kp=self.visible_kp.cpu().numpy(),
                 camera=np.array([self.image_size, self.focal_px, self.distance], np.float64), **extra)

    @classmethod
    def load(cls, path, device=None) -> PoseGrid:
        """Read a grid written by :meth:`save`."""
        with np.load(path, allow_pickle=False) as z:
            size, focal, distance = z["camera"]
            axes = tuple(z[f"axis_{i}"] for i in range(3)) if "axis_0" in z.files else None
            return cls(z["angles"], z["rotations"], torch.as_tensor(z["grid_kp"], device=device),
                       torch.as_tensor(z["visible_kp"], device=device), int(size), float(focal), float(distance),
                       axes)

    def search_tables(self, vertices, feature_hw: tuple[int, int], device=None,
                      coarse_step_deg: float = COARSE_STEP_DEG, coarse_vertices: int = COARSE_VERTICES) -> SearchTables:
        """The image-independent tables of the coarse-to-fine search, built once and cached per feature-map size,
        device and setting (see :class:`SearchTables`). ``vertices`` (K, 3): the ones the grid was built for;
        ``device``: a torch device, or ``"numpy"`` for numpy arrays (to search numpy feature maps)."""
        as_numpy = isinstance(device, str) and device == "numpy"
        if as_numpy:
            device = torch.device("cpu")              # built with torch, then converted
        elif device is None:
            device = self.grid_kp.device
        else:
            device = torch.device(device)
        h, w = int(feature_hw[0]), int(feature_hw[1])
        key = (h, w, "numpy" if as_numpy else str(device), float(coarse_step_deg), int(coarse_vertices))
        tables = self._tables.get(key)
        if tables is None:
            tables = SearchTables.build(self, vertices, (h, w), device, coarse_step_deg, coarse_vertices)
            if as_numpy:
                tables = tables.as_numpy()
            self._tables[key] = tables
        return tables

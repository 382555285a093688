"""Zero-1-to-3 relative views and the paper's 84-view grid (docs/ARCHITECTURE.md "Conventions").

The instance frame of an image is fixed by its input camera: that camera sits at pose (0, 0, 0) of the
instance frame ("P_y = I"), so a generated view's *nominal* rotation is ``pascal_pose_to_rotmat(Δaz, Δel, 0)``
(LookAt). Zero-1-to-3 itself orbits about the object's *up* axis from the input camera:
``az' = az₀ + Δaz, el' = el₀ + Δel`` (θ kept), which equals the nominal pose only when el₀ = 0 and θ₀ = 0.
"""

from __future__ import annotations

import numpy as np

from meshpose.geometry.pose import pascal_pose_to_rotmat

PAPER_DELTA_AZIMUTH_DEG = (0.0, 15.0, -15.0, 30.0, -30.0, 45.0, -45.0, 60.0, -60.0, 90.0, -90.0, 180.0)
PAPER_DELTA_ELEVATION_DEG = (0.0, 15.0, -15.0, 30.0, -30.0, 45.0, -45.0)
# The same count of azimuths spread over the whole orbit: the paper's grid puts 11 of its 12 within ±90° of the
# input, so an instance mesh's far half is trained from the Δaz = 180° column alone.
ORBIT_DELTA_AZIMUTH_DEG = (0.0, 30.0, -30.0, 60.0, -60.0, 90.0, -90.0, 120.0, -120.0, 150.0, -150.0, 180.0)
VIEW_GRIDS = {"paper": PAPER_DELTA_AZIMUTH_DEG, "orbit": ORBIT_DELTA_AZIMUTH_DEG}
VIEW_SUBSETS = ("spread", "balanced")

__all__ = [
    "PAPER_DELTA_AZIMUTH_DEG",
    "PAPER_DELTA_ELEVATION_DEG",
    "ORBIT_DELTA_AZIMUTH_DEG",
    "VIEW_GRIDS",
    "VIEW_SUBSETS",
    "paper_view_grid_deg",
    "zero123_pose_vector",
    "orbit_pose",
    "nominal_view_rotmat",
    "object_to_instance_rotmat",
]


def paper_view_grid_deg(num_views: int = 84, azimuths: str = "paper", subset: str = "spread") -> np.ndarray:
    """The paper's supplement grid (12 Δaz × 7 Δel), elevation-major, view 0 = (0, 0).

    Args:
        num_views: ``< 84`` takes a subset of the grid for ablations and smaller budgets (always including view 0).
        azimuths: 'paper' = the paper's Δaz (0, ±15, ±30, ±45, ±60, ±90, 180); 'orbit' = 12 Δaz every 30° around
            the whole orbit, with the paper's Δel (:data:`VIEW_GRIDS`).
        subset: how a subset is taken (:data:`VIEW_SUBSETS`). 'spread' = evenly spaced indices of the
            elevation-major grid; with 42 views that keeps only Δaz ≤ 0 at Δel 0 and ±15 and mostly Δaz > 0 (with
            180°) at Δel ±30 and ±45 (Δel 30 keeps 0, −15, −30 too), so each side of an object is seen from one
            band of elevations.
            'balanced' = the views split evenly over the 7 elevations, and in each elevation evenly spaced
            azimuths in the order of their value, every other elevation (by |Δel|) shifted by half a step; with
            42 views Δel 0 and ±30 keep Δaz 0, ±30, ±60, 180 and Δel ±15 and ±45 keep ±15, ±45, ±90 — every side
            at every elevation band, mirror-symmetric.
    Returns:
        (num_views, 2) float64 degrees [Δaz, Δel], in the full grid's order.
    """
    if azimuths not in VIEW_GRIDS:
        raise ValueError(f"azimuths must be one of {sorted(VIEW_GRIDS)}, got {azimuths!r}")
    if subset not in VIEW_SUBSETS:
        raise ValueError(f"subset must be one of {list(VIEW_SUBSETS)}, got {subset!r}")
    grid = np.array([(az, el) for el in PAPER_DELTA_ELEVATION_DEG for az in VIEW_GRIDS[azimuths]])
    if num_views >= len(grid):
        return grid
    if num_views < 1:
        raise ValueError(f"num_views must be ≥ 1, got {num_views}")
    if subset == "spread":
        idx = np.unique(np.round(np.linspace(0, len(grid) - 1, num_views)).astype(int))
    else:
        idx = _balanced_subset(num_views, np.asarray(VIEW_GRIDS[azimuths]), np.asarray(PAPER_DELTA_ELEVATION_DEG))
    return grid[idx]


def _balanced_subset(num_views: int, azimuths_deg: np.ndarray, elevations_deg: np.ndarray) -> np.ndarray:
    """Indices (num_views,) int into the elevation-major grid of ``azimuths_deg`` × ``elevations_deg``."""
    n_az, n_el = len(azimuths_deg), len(elevations_deg)
    per_row = np.full(n_el, num_views // n_el)
    per_row[: num_views % n_el] += 1  # the grid lists Δel 0 first, then ±15, ±30, ±45
    by_value = np.argsort(azimuths_deg, kind="stable")  # the grids' Δaz lie in (−180°, 180°]
    start = int(np.flatnonzero(azimuths_deg[by_value] == 0.0)[0])  # Δaz 0 heads every row: view 0 is kept
    band = np.searchsorted(np.unique(np.abs(elevations_deg)), np.abs(elevations_deg))
    picks = []
    for row, (k, level) in enumerate(zip(per_row, band, strict=True)):
        if k == 0:
            continue
        step = n_az / k
        offsets = np.floor(np.arange(k) * step + (level % 2) * step / 2 + 1e-9).astype(int)  # step ≥ 1: distinct
        picks.extend(row * n_az + by_value[(start + offsets) % n_az])
    return np.sort(np.asarray(picks, dtype=int))


def zero123_pose_vector(delta_azimuth, delta_elevation, delta_radius=0.0) -> np.ndarray:
    """Zero-1-to-3's conditioning vector ``[Δpolar, sin Δaz, cos Δaz, Δr]`` with ``Δpolar = −Δel``.

    Args: radians (and scene units for Δr), broadcastable (...). Returns (..., 4) float32.
    """
    az, el, r = np.broadcast_arrays(np.asarray(delta_azimuth, float), np.asarray(delta_elevation, float),
                                    np.asarray(delta_radius, float))
    return np.stack([-el, np.sin(az), np.cos(az), r], -1).astype(np.float32)


def orbit_pose(azimuth0, elevation0, theta0, delta_azimuth, delta_elevation):
    """True pose of a Zero-1-to-3 view in the object frame (radians): ``(a₀+Δaz, e₀+Δel, θ₀)``."""
    return (np.asarray(azimuth0) + np.asarray(delta_azimuth), np.asarray(elevation0) + np.asarray(delta_elevation),
            np.broadcast_to(np.asarray(theta0, float), np.broadcast(azimuth0, delta_azimuth).shape))


def nominal_view_rotmat(delta_azimuth, delta_elevation) -> np.ndarray:
    """The paper's ``P_m = P_y·ΔP_m`` with ``P_y = I``: instance-frame→camera rotation (..., 3, 3)."""
    return pascal_pose_to_rotmat(delta_azimuth, delta_elevation, np.zeros_like(np.asarray(delta_azimuth, float)))


def object_to_instance_rotmat(input_rotmat) -> np.ndarray:
    """G with ``X_inst = G·X_obj``: the instance frame in which the input camera has pose (0, 0, 0).

    input_rotmat: (..., 3, 3) object→camera rotation of the input image. Returns (..., 3, 3).
    """
    R0 = pascal_pose_to_rotmat(0.0, 0.0, 0.0)
    return R0.T @ np.asarray(input_rotmat)

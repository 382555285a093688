"""Outward normals of a neural mesh's proxy surface, from its vertices alone.

The proxy is the icosphere of ``meshpose.model.neural_mesh.make_icosphere``, optionally flattened along the object's
up axis (z): an origin-centred, axis-aligned ellipsoid ``x²/a² + y²/b² + z²/c² = 1`` (the sphere when a = b = c).
Its semi-axes are fitted to the vertices by linear least squares in (1/a², 1/b², 1/c²), which is exact for a scaled
icosphere, so every consumer (the fast search's front-facing test, the scorers) gets the right normals without the
proxy's parameters being carried beside its vertices.
"""

from __future__ import annotations

import numpy as np

__all__ = ["proxy_normals"]

# relative spread of the fitted 1/a², 1/b², 1/c² below which the proxy is taken for a sphere (normals v/‖v‖ exactly)
_SPHERE_TOLERANCE = 1e-4


def proxy_normals(vertices) -> np.ndarray:
    """(K, 3) float64 unit outward normals of the origin-centred ellipsoid through ``vertices`` (K, 3), object
    units, mesh frame: ``(x/a², y/b², z/c²)`` normalised. Falls back to ``v/‖v‖`` (the sphere's normals) when the
    fit is a sphere, or not an ellipsoid (fewer than 3 independent squared coordinates, a non-positive axis)."""
    V = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    radial = V / np.maximum(np.linalg.norm(V, axis=1, keepdims=True), 1e-12)
    if len(V) < 3:
        return radial
    inverse_sq, _, rank, _ = np.linalg.lstsq(V * V, np.ones(len(V)), rcond=None)
    if rank < 3 or np.any(inverse_sq <= 0) or np.ptp(inverse_sq) <= _SPHERE_TOLERANCE * inverse_sq.max():
        return radial
    n = V * inverse_sq
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)

"""Outward normals of a neural mesh's proxy surface, from its vertices alone.

The proxy is the icosphere of ``meshpose.model.neural_mesh.make_icosphere``, optionally flattened along the object's
up axis (z): an origin-centred, axis-aligned ellipsoid ``x²/a² + y²/b² + z²/c² = 1`` (the sphere when a = b = c).
Its semi-axes are fitted to the vertices by linear least squares in (1/a², 1/b², 1/c²), which is exact for a scaled
icosphere, so every consumer (the fast search's front-facing test, the scorers) gets the right normals without the
proxy's parameters being carried beside its vertices.
"""

from __future__ import annotations

import numpy as np
from array_api_compat import array_namespace, device

from meshpose.arrays import to_numpy

__all__ = ["proxy_normals"]

# relative spread of the fitted 1/a², 1/b², 1/c² below which the proxy is taken for a sphere (normals v/‖v‖ exactly)
_SPHERE_TOLERANCE = 1e-4


def proxy_normals(vertices):
    """(K, 3) unit outward normals of the origin-centred ellipsoid through ``vertices`` (K, 3) float, object units,
    mesh frame: ``(x/a², y/b², z/c²)`` normalised, in the vertices' array library (numpy or torch), dtype and device.

    When the fit is a sphere — or not an ellipsoid (fewer than 3 independent squared coordinates, a non-positive
    axis) — the normals are ``v/‖v‖`` computed in the vertices' own dtype: for the sphere, bit for bit the normals
    the search used before the proxy could be a spheroid, so the default model's scores do not move.
    """
    xp = array_namespace(vertices)
    V = xp.asarray(vertices)
    V64 = np.asarray(to_numpy(V), dtype=np.float64).reshape(-1, 3)
    inverse_sq, rank = np.ones(3), 0
    if len(V64) >= 3:
        inverse_sq, _, rank, _ = np.linalg.lstsq(V64 * V64, np.ones(len(V64)), rcond=None)
    if rank < 3 or np.any(inverse_sq <= 0) or np.ptp(inverse_sq) <= _SPHERE_TOLERANCE * inverse_sq.max():
        return V / xp.linalg.vector_norm(V, axis=-1, keepdims=True)
    n = V64 * inverse_sq
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    return xp.asarray(n, dtype=V.dtype, device=device(V))

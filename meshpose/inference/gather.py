"""The vertex-sampled render-and-compare score by gather, written once for numpy and torch arrays.

The fast search (``meshpose.inference.search``) runs on whatever array library its feature map comes in: torch
(the training encoder, any device) or numpy (the exported estimator, ``meshpose.inference.exported``, which must
not import torch). The functions here take the library from their arguments through the Python array API
(``array_api_compat``) and import neither library themselves.

* :func:`padded_similarity`: per-vertex similarity maps S_k(p) = ⟨θ_k, F(p)⟩ of one feature map F (d, h, w),
  flat with a one-cell zero border: a bilinear footprint that leaves the map reads zeros (``grid_sample``'s zero
  padding) without a bounds test.
* :class:`GatherScorer`: scores and gradients of arbitrary rotations against that flat array.
* :func:`to_numpy`: any of these arrays → numpy, on the CPU.
"""

from __future__ import annotations

import contextlib
import math

import numpy as np
from array_api_compat import array_namespace, device, is_torch_array

from meshpose.arrays import to_numpy
from meshpose.geometry.proxy import proxy_normals

__all__ = ["to_numpy", "take_rows", "no_grad_for", "camera_params", "clutter_similarity_map", "padded_similarity",
           "GatherScorer", "feature_map_scorer"]


def take_rows(values, index):
    """``values[index]`` along axis 0 for non-negative int64 ``index``: torch's ``index_select`` (about 4× faster
    than ``take``, and than array_api_compat's ``take``, which first remaps negative indices), numpy's ``take``."""
    if is_torch_array(values):
        return values.index_select(0, index)
    return np.take(values, index, axis=0)


def no_grad_for(x):
    """``torch.no_grad()`` when ``x`` is a torch tensor, a no-op context otherwise (numpy has no autograd)."""
    if is_torch_array(x):
        import torch

        return torch.no_grad()
    return contextlib.nullcontext()


def clutter_similarity_map(feature_map, clutter_features):
    """NeMo's clutter score: max over clutter (background) features c of ⟨c, F(p)⟩.

    feature_map: (d, h, w) float; clutter_features: (C, d) unit rows (converted to the feature map's library).
    Returns (h, w) float32 in the feature map's library and device.
    """
    xp = array_namespace(feature_map)
    F = xp.asarray(feature_map, dtype=xp.float32)
    d, h, w = F.shape
    return xp.reshape(xp.max(_like(clutter_features, F) @ xp.reshape(F, (d, h * w)), axis=0), (h, w))


def padded_similarity(feature_map, features, clutter_features=None, background_weight: float = 1.0):
    """Similarity maps with a one-cell zero border, flat: (K, (h+2)·(w+2)) float32.

    Args:
        feature_map: (d, h, w) float, unit vectors over d (one image's encoder output), numpy or torch.
        features: (K, d) unit rows of the neural mesh (converted to the feature map's library and device).
        clutter_features: optional (C, d) background features; then every row is ``S_k − background_weight·B``
            with B the :func:`clutter_similarity_map`: a vertex counts by how much better it explains its pixel
            than the clutter model does.
    Returns:
        row k, cell (i, j) at ``k·(h+2)·(w+2) + (i+1)·(w+2) + (j+1)``, in the feature map's library.
    """
    xp = array_namespace(feature_map)
    F = xp.asarray(feature_map, dtype=xp.float32)
    d, h, w = F.shape
    theta = _like(features, F)
    padded = xp.zeros((d, h + 2, w + 2), dtype=xp.float32, device=device(F))
    padded[:, 1:-1, 1:-1] = F
    S = theta @ xp.reshape(padded, (d, (h + 2) * (w + 2)))
    if clutter_features is not None:
        S = S - background_weight * xp.reshape(clutter_similarity_map(padded, clutter_features), (1, -1))
    return S


def _like(values, reference, dtype=None):
    """``values`` as an array of ``reference``'s library and device, in ``dtype`` (default: ``reference``'s)."""
    xp = array_namespace(reference)
    if not is_torch_array(reference):
        values = to_numpy(values)
    return xp.asarray(values, dtype=reference.dtype if dtype is None else dtype, device=device(reference))


class GatherScorer:
    """Scores (and their gradients) of arbitrary rotations against one image's flat similarity array (all
    vertices, or the subset ``vertex_index``), in the array library of ``flat``.

    Per rotation R (mesh → camera) and vertex k: P = R·V_k, camera point C = P + (0, 0, −D), cell coordinates
    x = s·P_x/z + w/2 − ½, y = −s·P_y/z + h/2 − ½ (z = −C_z, s = focal·w/S), visible iff front-facing and inside;
    the score is the mean over visible vertices of the bilinear sample (one ``take`` of the four corners in a
    zero-bordered flat array). The gradient is taken w.r.t. a camera-frame rotation vector ω of ``exp([ω]×)·R``
    (so dP = ω × P), with the visibility held fixed, from the bilinear interpolant's derivatives:
    ∇_ω = mean_k P_k × ∂val_k/∂P_k.

    Args:
        flat: (K·(h+2)·(w+2),) or (K, (h+2)·(w+2)) from :func:`padded_similarity` (numpy or torch, any dtype).
        feature_hw: (h, w) of the feature map.
        vertices: (K, 3) mesh vertices (centred icosphere); normals: (K, 3) unit outward normals (default: the
            proxy's, ``meshpose.geometry.proxy``). vertex_index: optional subset of rows to score with.
        camera: VirtualCamera-like (``image_size``, ``focal_px``, ``distance``) or (S, focal_px, distance).
    """

    def __init__(self, flat, feature_hw: tuple[int, int], vertices, camera, normals=None, vertex_index=None):
        xp = self.xp = array_namespace(flat)
        self.flat = xp.reshape(flat, (-1,))
        self.h, self.w = int(feature_hw[0]), int(feature_hw[1])
        size, focal, self.distance = camera_params(camera)
        self.sx, self.sy = focal * self.w / size, focal * self.h / size
        V = _like(vertices, self.flat)
        N = proxy_normals(V) if normals is None else _like(normals, self.flat)
        dev = device(self.flat)
        rows = xp.arange(V.shape[0], dtype=xp.int64, device=dev)
        if vertex_index is not None:          # score with these vertices only (rows of ``flat`` stay vertex k's)
            rows = _like(vertex_index, self.flat, xp.int64)
            V, N = xp.take(V, rows, axis=0), xp.take(N, rows, axis=0)
        self.K = V.shape[0]
        self.VN = xp.concat([V, N]).T                                               # (3, 2K)
        if is_torch_array(self.VN):
            self.VN = self.VN.contiguous()
        # front-facing ⇔ (R·n)·(R·V + t) < 0 ⇔ (R·n)_z > n·V / D, as (R·n)·(R·V) = n·V
        self.front_threshold = xp.sum(N * V, axis=-1) / self.distance
        # a point at distance r from the centre projects within f·r/√(D² − r²) px of the principal point, so
        # when that stays inside the image for every vertex no inside test (or clamping) is needed
        r = float(xp.max(xp.linalg.vector_norm(V, axis=-1))) if self.K else 0.0
        self.always_inside = r < self.distance and focal * r / math.sqrt(self.distance**2 - r**2) < size / 2 - 1e-3
        stride = (self.h + 2) * (self.w + 2)
        self.rows = rows * stride + (self.w + 3)
        dt = V.dtype

        def const(values, shape=(1, 2, 1), dtype=dt):
            return xp.reshape(xp.asarray(values, dtype=dtype, device=dev), shape)

        self.offsets = const([0, 1, self.w + 2, self.w + 3], (4,), xp.int64)
        self.scale = const([self.sx, -self.sy])
        self.shift = const([self.w / 2.0 - 0.5, self.h / 2.0 - 0.5])
        self.limit = const([self.w - 0.5, self.h - 0.5])
        self.low = const([-1.0, -1.0])
        self.cell_stride = const([1.0, self.w + 2.0])
        self.one, self.eps = const([1.0], (1, 1)), const([1e-6], (1, 1))

    def __call__(self, rotations, grad: bool = False):
        """rotations (..., 3, 3) (numpy or the scorer's library) → scores (...) [, gradients (..., 3) w.r.t. the
        camera-frame rotation vector], in the scorer's library, dtype and device."""
        xp = self.xp
        rotations = _like(rotations, self.flat)
        lead = tuple(rotations.shape[:-2])
        R = xp.reshape(rotations, (-1, 3))
        n, K = R.shape[0] // 3, self.K
        P = xp.reshape(R @ self.VN, (n, 3, 2 * K))
        Pxy, Pz = P[:, :2, :K], P[:, 2, :K]
        vis = P[:, 2, K:] > self.front_threshold
        depth = self.distance - Pz
        iz = 1.0 / (depth if self.always_inside else xp.maximum(depth, self.eps))
        xy = Pxy * (iz[:, None, :] * self.scale) + self.shift                     # (n, 2, K) cell coordinates
        if not self.always_inside:
            vis = vis & xp.all((xy > -0.5) & (xy < self.limit), axis=1)
            xy = xp.maximum(xp.minimum(xy, self.limit), self.low)
        corner = xp.floor(xy)
        f = xy - corner
        fx, fy = f[:, 0], f[:, 1]
        base = xp.astype(xp.sum(corner * self.cell_stride, axis=1), xp.int64) + self.rows
        index = xp.reshape(base[..., None] + self.offsets, (-1,))
        v = xp.reshape(take_rows(self.flat, index), (n, K, 2, 2))
        dv = v[..., 1] - v[..., 0]                                                 # (n, K, 2) along x, rows y0, y1
        rows_x = v[..., 0] + fx[..., None] * dv                                    # x-interpolated rows
        top, dy = rows_x[..., 0], rows_x[..., 1] - rows_x[..., 0]
        weight = xp.astype(vis, top.dtype)
        count = xp.sum(weight, axis=-1, keepdims=True)
        weight = weight / xp.maximum(count, self.one)
        scores = xp.reshape(xp.sum((top + fy * dy) * weight, axis=-1), lead)
        if not grad:
            return scores
        dx = dv[..., 0] + fy * (dv[..., 1] - dv[..., 0])                            # ∂val/∂x
        a_xy = xp.stack([dx, dy], axis=1) * (weight * iz)[:, None, :] * self.scale  # ∂/∂P_x, ∂/∂P_y (weighted)
        a_z = xp.sum(a_xy * Pxy, axis=1) * iz                                      # ∂/∂P_z
        A = xp.concat([a_xy, a_z[:, None, :]], axis=1)
        g = xp.sum(xp.linalg.cross(P[:, :, :K], A, axis=1), axis=-1)               # Σ_k P_k × ∂val_k/∂P_k
        return scores, xp.reshape(g, (*lead, 3))


def feature_map_scorer(feature_map, vertices, features, camera, clutter_features=None, background_weight: float = 1.0,
                       normals=None) -> GatherScorer:
    """The :class:`GatherScorer` of all ``vertices`` (K, 3) with ``features`` (K, d) against one (d, h, w) unit
    feature map (numpy or torch; the scorer works in its library), the clutter term as :func:`padded_similarity`."""
    xp = array_namespace(feature_map)
    F = xp.asarray(feature_map, dtype=xp.float32)
    flat = padded_similarity(F, features, clutter_features, background_weight)
    return GatherScorer(flat, (int(F.shape[1]), int(F.shape[2])), vertices, camera, normals)


def camera_params(camera) -> tuple[int, float, float]:
    """(image_size S px, focal_px, distance object units) from a VirtualCamera-like object or a 3-tuple."""
    if isinstance(camera, (tuple, list)):
        size, focal, distance = camera
    else:
        size, focal, distance = camera.image_size, camera.focal_px, camera.distance
    return int(size), float(focal), float(distance)

"""Batched z-buffer triangle rasteriser in pure torch (no GL, no compiled extensions).

Camera convention (docs/ARCHITECTURE.md, ``meshpose.geometry.pose.project_points``): the camera frame looks along −z,
depth is ``w = −z_cam``, a camera-frame point (x, y, z) lands on pixel coordinates
``u = f·x/w + cx`` (column) and ``v = −f·y/w + cy`` (row). Pixel (row i, column j) has its centre at
(u, v) = (j + 0.5, i + 0.5) and is covered by a triangle when that centre lies inside the projected triangle.

The whole batch is rasterised without a Python loop over faces or pixels: every face is split into the pixel
rows of its bounding box, the covered column interval of each row is solved from the three (linear) barycentric
constraints, the covered (face, pixel) pairs are enumerated with ``repeat_interleave``, and the z-buffer is
resolved per pixel with one ``scatter_reduce('amax')`` on an int64 key that packs the inverse depth (high 32
bits) and the face id (low 32 bits). Barycentrics and depth are then recomputed only for the winning face of
each covered pixel. Faces are processed in chunks of at most ``max_pairs`` bounding-box pixels to bound memory.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

__all__ = ["Fragments", "rasterize", "interpolate"]

# Tolerance of the inside test, as a distance in pixels outside an edge: a pixel centre on an edge shared by two
# triangles may round to "outside" for both (float32 coordinates of ~1000 px carry ~1e-4 px of rounding);
# accepting 1e-3 px closes those pinholes and the z-buffer picks one of the two.
_INSIDE_EPS_PX = 1e-3
# Faces whose projected doubled area (px²) is below this are edge-on and cover no pixel centre reliably.
_MIN_AREA2 = 1e-10


@dataclass
class Fragments:
    """Per-pixel result of :func:`rasterize` for a batch of B images of H×W pixels.

    Attributes:
        face_ids: (B, H, W) int64, index into ``faces`` of the visible face, −1 on background.
        bary: (B, H, W, 3) float32, perspective-correct barycentric weights of the visible face's three
            vertices (sum to 1; ≥ 0 up to pixel centres within 1e-3 px outside an edge), zeros on background.
        depth: (B, H, W) float32, depth −z_cam of the visible surface in camera-frame units, +inf on background.
        mask: (B, H, W) bool, True where a face is visible.
    """

    face_ids: torch.Tensor
    bary: torch.Tensor
    depth: torch.Tensor
    mask: torch.Tensor


def _image_hw(image_size) -> tuple[int, int]:
    if isinstance(image_size, int):
        return image_size, image_size
    h, w = image_size
    return int(h), int(w)


def _per_image(value, batch: int, width: int, device) -> torch.Tensor | None:
    """A camera parameter given once ((width,) or scalar) or per image ((B, width) or (B,)) as (B, width) float32."""
    tensor = torch.as_tensor(value, dtype=torch.float32, device=device)
    if tensor.numel() == width:
        return tensor.reshape(1, width).expand(batch, width)
    if tensor.numel() == batch * width:
        return tensor.reshape(batch, width)
    return None


def _face_setup(verts_cam: torch.Tensor, faces: torch.Tensor, height: int, width: int, focal, principal, near):
    """Project the faces and compute each face's rasterisation constants.

    Screen barycentrics of a face at pixel coordinates (u, v) are ``l1 = A·du + B·dv``, ``l2 = C·du + D·dv``,
    ``l0 = 1 − l1 − l2`` with (du, dv) = (u − u0, v − v0) relative to its vertex 0; the inverse depth 1/w is
    affine in them: ``1/w = 1/w0 + l1·(1/w1 − 1/w0) + l2·(1/w2 − 1/w0)``.

    Returns:
        coefs: (B·F, 9) float32 per face: u0, v0 (px), A, B, C, D (1/px), 1/w0, 1/w1 − 1/w0, 1/w2 − 1/w0.
        box: (B·F, 4) int64 per face: first column, first row, number of columns and rows of its pixel box.
        counts: (B·F,) int64 pixels in the box (0 for culled faces).
    """
    batch = verts_cam.shape[0]
    fvals = _per_image(focal, batch, 1, verts_cam.device)
    cvals = _per_image(principal, batch, 2, verts_cam.device)
    if fvals is None or cvals is None:
        raise ValueError("focal must be a scalar or (B,), principal (2,) or (B, 2)")

    # Float64 for the per-face constants (cheap: one row per face): a vertex close to the near plane projects
    # thousands of pixels away, and the edge cross products of such a sliver lose all float32 digits.
    verts_cam, fvals, cvals = verts_cam.double(), fvals.double(), cvals.double()
    w = -verts_cam[..., 2]  # (B, V) depth of each vertex
    inv_w = 1.0 / w.clamp(min=near)
    u = fvals * verts_cam[..., 0] * inv_w + cvals[:, :1]
    v = -fvals * verts_cam[..., 1] * inv_w + cvals[:, 1:]

    # Per face corner: (B, F, 3).
    fu, fv, fiw, fw = u[:, faces], v[:, faces], inv_w[:, faces], w[:, faces]
    e1u, e1v = fu[..., 1] - fu[..., 0], fv[..., 1] - fv[..., 0]
    e2u, e2v = fu[..., 2] - fu[..., 0], fv[..., 2] - fv[..., 0]
    area2 = e1u * e2v - e1v * e2u
    visible = (fw.min(dim=-1).values > near) & (area2.abs() > _MIN_AREA2)
    safe_area2 = torch.where(visible, area2, torch.ones_like(area2))
    coefs = torch.stack(
        [
            fu[..., 0], fv[..., 0],
            e2v / safe_area2, -e2u / safe_area2,
            -e1v / safe_area2, e1u / safe_area2,
            fiw[..., 0], fiw[..., 1] - fiw[..., 0], fiw[..., 2] - fiw[..., 0],
        ],
        dim=-1,
    ).reshape(-1, 9).float()

    # Pixel j is a candidate when its centre j + 0.5 lies in [min u, max u]; clamp before the int cast so that
    # huge coordinates of faces near the camera cannot overflow.
    col0 = torch.ceil(fu.min(dim=-1).values.clamp(-1.0, width + 1.0) - 0.5).long().clamp(min=0)
    col1 = torch.floor(fu.max(dim=-1).values.clamp(-1.0, width + 1.0) - 0.5).long().clamp(max=width - 1)
    row0 = torch.ceil(fv.min(dim=-1).values.clamp(-1.0, height + 1.0) - 0.5).long().clamp(min=0)
    row1 = torch.floor(fv.max(dim=-1).values.clamp(-1.0, height + 1.0) - 0.5).long().clamp(max=height - 1)
    ncols = (col1 - col0 + 1).clamp(min=0)
    nrows = torch.where(visible, (row1 - row0 + 1).clamp(min=0), torch.zeros_like(row0))
    box = torch.stack([col0, row0, ncols, nrows], dim=-1).reshape(-1, 4)
    return coefs, box, (ncols * nrows).reshape(-1)


def _span(intercept: torch.Tensor, slope: torch.Tensor, tolerance: torch.Tensor):
    """Real interval [lo, hi] of k where ``intercept + k·slope ≥ −tolerance`` (empty: lo = +inf)."""
    bound = (-tolerance - intercept) / torch.where(slope == 0, torch.ones_like(slope), slope)
    inf = torch.full_like(bound, float("inf"))
    lo = torch.where(slope > 0, bound, torch.where((slope == 0) & (intercept < -tolerance), inf, -inf))
    hi = torch.where(slope < 0, bound, inf)
    return lo, hi


def _screen_bary(coefs: torch.Tensor, px: torch.Tensor, py: torch.Tensor):
    """Screen-space barycentrics (l1, l2) and inverse depth at pixel centres (px, py) for per-item face coefs."""
    du = px - coefs[:, 0]
    dv = py - coefs[:, 1]
    l1 = du * coefs[:, 2] + dv * coefs[:, 3]
    l2 = du * coefs[:, 4] + dv * coefs[:, 5]
    inv_depth = coefs[:, 6] + l1 * coefs[:, 7] + l2 * coefs[:, 8]
    return l1, l2, inv_depth


def _zbuffer_chunk(keys, coefs, box, face_index, num_faces, height, width):
    """Scan-convert the faces ``face_index`` (into B·F) and fold their pixels into the z-buffer ``keys``.

    Each face is split into the pixel rows of its box; on a row the three barycentric constraints l ≥ −tol are
    linear in the column, so the covered columns form one interval computed per row. Only covered (face, pixel)
    pairs are then enumerated, and each needs just its inverse depth, affine along the row.
    """
    device = keys.device
    nrows = box.index_select(0, face_index)[:, 3]
    num_rows = int(nrows.sum())
    row_face = face_index[torch.repeat_interleave(nrows, output_size=num_rows)]
    row_in_box = torch.arange(num_rows, device=device) - torch.repeat_interleave(
        torch.cumsum(nrows, 0) - nrows, nrows, output_size=num_rows
    )
    fbox = box.index_select(0, row_face)
    c = coefs.index_select(0, row_face)
    row = fbox[:, 1] + row_in_box
    du0 = (fbox[:, 0].float() + 0.5) - c[:, 0]
    dv = (row.float() + 0.5) - c[:, 1]
    q1 = du0 * c[:, 2] + dv * c[:, 3]
    q2 = du0 * c[:, 4] + dv * c[:, 5]
    s1, s2 = c[:, 2], c[:, 4]
    # A barycentric changes by |∇l| per pixel, so the pixel tolerance is _INSIDE_EPS_PX·|∇l| in its units.
    lo1, hi1 = _span(q1, s1, _INSIDE_EPS_PX * torch.hypot(c[:, 2], c[:, 3]))
    lo2, hi2 = _span(q2, s2, _INSIDE_EPS_PX * torch.hypot(c[:, 4], c[:, 5]))
    lo0, hi0 = _span(1.0 - q1 - q2, -(s1 + s2), _INSIDE_EPS_PX * torch.hypot(s1 + s2, c[:, 3] + c[:, 5]))
    last = fbox[:, 2] - 1
    lo = torch.maximum(torch.maximum(lo0, lo1), lo2).clamp(-1.0, float(width))
    hi = torch.minimum(torch.minimum(hi0, hi1), hi2).clamp(-1.0, float(width))
    k_lo = torch.ceil(lo).long().clamp(min=0)
    k_hi = torch.minimum(torch.floor(hi).long(), last)
    counts = (k_hi - k_lo + 1).clamp(min=0)

    k_lo_f = k_lo.float()
    slope_z = s1 * c[:, 7] + s2 * c[:, 8]
    start_z = c[:, 6] + (q1 + k_lo_f * s1) * c[:, 7] + (q2 + k_lo_f * s2) * c[:, 8]
    image = torch.div(row_face, num_faces, rounding_mode="floor")
    first_pixel = (image * height + row) * width + fbox[:, 0] + k_lo
    # Keep the rows that cover pixels, with what their pairs need: (count, first pixel, face id), (1/w, d(1/w)/dk).
    rows = counts.nonzero().squeeze(1)
    row_ints = torch.stack([counts, first_pixel, row_face - image * num_faces], dim=-1)[rows]
    row_floats = torch.stack([start_z, slope_z], dim=-1)[rows]
    counts = row_ints[:, 0]
    total = int(counts.sum())
    if total == 0:
        return
    row_start = torch.cumsum(counts, 0) - counts
    row_ints[:, 1] -= row_start  # first pixel of a row minus its first pair index

    pair_row = torch.repeat_interleave(counts, output_size=total)
    pair = torch.arange(total, device=device)
    pair_ints = row_ints.index_select(0, pair_row)
    pair_floats = row_floats.index_select(0, pair_row)
    step = (pair - row_start.index_select(0, pair_row)).float()
    inv_depth = torch.addcmul(pair_floats[:, 0], step, pair_floats[:, 1])
    pixel = pair_ints[:, 1] + pair
    # Positive float32 bit patterns order like the floats, so the max key is the nearest (largest 1/w) face;
    # a non-positive 1/w gives a key below the −1 of an empty pixel and never wins.
    key = (inv_depth.view(torch.int32).long() << 32) | pair_ints[:, 2]
    keys.scatter_reduce_(0, pixel, key, reduce="amax", include_self=True)


def rasterize(
    verts_cam,
    faces,
    image_size,
    focal,
    principal,
    near: float = 1e-2,
    max_pairs: int = 1 << 22,
) -> Fragments:
    """Rasterise a batch of triangle meshes given in the camera frame.

    Args:
        verts_cam: (B, V, 3) float32 vertex positions in the camera frame (looking along −z), any length unit.
        faces: (F, 3) int64 vertex indices, shared by the batch. Both windings are rasterised (no back-face culling).
        image_size: (H, W) pixels, or one int for a square image.
        focal: focal length in pixels, a float or (B,).
        principal: principal point (cx, cy) in pixels, (2,) or (B, 2); (W/2, H/2) for a centred camera.
        near: faces with any vertex at depth −z ≤ ``near`` (camera units) are culled whole (no clipping).
        max_pairs: most (face, pixel) pairs of face bounding boxes handled at once; bounds the memory
            (≈ 60 bytes per pair, about half of the box pairs are covered).
    Returns:
        :class:`Fragments` with face ids, perspective-correct barycentrics, depth (−z_cam) and mask, (B, H, W, ...).
        Computed without gradients.
    """
    height, width = _image_hw(image_size)
    with torch.no_grad():
        verts_cam = torch.as_tensor(verts_cam, dtype=torch.float32)
        if verts_cam.dim() != 3 or verts_cam.shape[-1] != 3:
            raise ValueError(f"verts_cam must be (B, V, 3), got {tuple(verts_cam.shape)}")
        device = verts_cam.device
        faces = torch.as_tensor(faces, dtype=torch.int64, device=device)
        batch, num_faces = verts_cam.shape[0], faces.shape[0]

        coefs, box, counts = _face_setup(verts_cam, faces, height, width, focal, principal, near)
        keys = torch.full((batch * height * width,), -1, dtype=torch.int64, device=device)
        face_index = counts.nonzero().squeeze(1)
        if len(face_index):
            # Chunk boundaries on the running pair count; a single face larger than max_pairs gets its own chunk.
            running = torch.cumsum(counts[face_index], 0)
            chunk_id = torch.div(running - 1, max_pairs, rounding_mode="floor")
            chunks = torch.arange(int(chunk_id[-1]) + 1, device=device)
            begin = 0
            for end in torch.searchsorted(chunk_id, chunks, right=True).tolist():
                if end > begin:  # a face larger than max_pairs leaves the chunk ids it skips empty
                    _zbuffer_chunk(keys, coefs, box, face_index[begin:end], num_faces, height, width)
                begin = end

        # Recompute barycentrics and depth for the winning face of each covered pixel.
        pixel = (keys >= 0).nonzero().squeeze(1)
        face_local = keys[pixel] & 0xFFFFFFFF
        image = torch.div(pixel, height * width, rounding_mode="floor")
        rest = pixel - image * (height * width)
        row = torch.div(rest, width, rounding_mode="floor")
        col = rest - row * width
        winner_coefs = coefs[image * num_faces + face_local]
        l1, l2, inv_depth = _screen_bary(winner_coefs, col.float() + 0.5, row.float() + 0.5)
        corner_inv_w = winner_coefs[:, 6:9]
        # Perspective-correct weights l_k/w_k, normalised. Not clamped: at pixel centres within the inside-test
        # tolerance of an edge a weight may be slightly negative, and the interpolated point then stays exactly on
        # the face's plane and on the pixel's ray.
        weights = torch.stack(
            [(1.0 - l1 - l2) * corner_inv_w[:, 0],
             l1 * (corner_inv_w[:, 0] + corner_inv_w[:, 1]),
             l2 * (corner_inv_w[:, 0] + corner_inv_w[:, 2])],
            dim=-1,
        )
        bary = torch.zeros(batch * height * width, 3, dtype=torch.float32, device=device)
        bary[pixel] = weights / weights.sum(dim=-1, keepdim=True)
        depth = torch.full((batch * height * width,), float("inf"), dtype=torch.float32, device=device)
        depth[pixel] = 1.0 / inv_depth
        face_ids = torch.full((batch * height * width,), -1, dtype=torch.int64, device=device)
        face_ids[pixel] = face_local

    return Fragments(
        face_ids=face_ids.reshape(batch, height, width),
        bary=bary.reshape(batch, height, width, 3),
        depth=depth.reshape(batch, height, width),
        mask=(face_ids >= 0).reshape(batch, height, width),
    )


def interpolate(fragments: Fragments, faces, vertex_attrs: torch.Tensor) -> torch.Tensor:
    """Interpolate per-vertex attributes at every pixel with the fragments' barycentrics.

    Args:
        fragments: output of :func:`rasterize` for B images of H×W.
        faces: (F, 3) int64, the faces passed to :func:`rasterize`.
        vertex_attrs: (B, V, C) or (1, V, C) float tensor (e.g. per-vertex features), shared by the batch when 1.
    Returns:
        (B, H, W, C) in vertex_attrs' dtype, zeros on background; differentiable w.r.t. ``vertex_attrs``.
    """
    batch, height, width = fragments.face_ids.shape
    attrs_batch, num_verts, channels = vertex_attrs.shape
    if attrs_batch not in (1, batch):
        raise ValueError(f"vertex_attrs batch must be 1 or {batch}, got {attrs_batch}")
    faces = torch.as_tensor(faces, dtype=torch.int64, device=vertex_attrs.device)
    face_ids = fragments.face_ids.reshape(-1)
    pixel = (face_ids >= 0).nonzero().squeeze(1)
    corners = faces[face_ids[pixel]]  # (P, 3) vertex indices
    if attrs_batch > 1:
        image = torch.div(pixel, height * width, rounding_mode="floor")
        corners = corners + (image * num_verts)[:, None]
    flat_attrs = vertex_attrs.reshape(-1, channels)
    bary = fragments.bary.reshape(-1, 3)[pixel].to(vertex_attrs.dtype)
    values = sum(bary[:, k : k + 1] * flat_attrs.index_select(0, corners[:, k]) for k in range(3))
    out = vertex_attrs.new_zeros(batch * height * width, channels)
    out = out.index_put((pixel,), values)
    return out.reshape(batch, height, width, channels)

"""Front/back self-check of generated views, from the instance meshes being trained (no ground truth).

Zero-1-to-3 often draws a view's far side wrong: a front where the back should be (the "Janus" failure its
authors and the 3-D generation literature describe for unseen sides), or a plausible but invented back. A view
drawn so looks like the object turned 180° about its up axis, so the half-trained instance mesh — fitted mostly by
the many correct views — prefers that *twin* pose to the one the view was generated at. This module scores each
view at both poses; the trainer then leaves the views whose twin wins out of the remaining epochs, or trains them
at the twin pose (``train.view_check``).

Frames: rotations are mesh → camera (the trainer's convention); the mesh frame is an upright instance frame
(z up: orbit calibration's frame, and nearly so the paper's nominal frame).
"""

from __future__ import annotations

import numpy as np
import torch

from meshpose.geometry.proxy import proxy_normals
from meshpose.inference.scoring import padded_similarity, score_rotations

__all__ = ["UP", "twin_rotations", "view_twin_scores"]

UP = (0.0, 0.0, 1.0)


def twin_rotations(rotations, up=UP) -> torch.Tensor:
    """The front/back twin of each pose: the object turned 180° about its ``up`` axis, ``R·F`` with F = 2uuᵀ − I.

    rotations: (..., 3, 3) mesh → camera, any float dtype. Returns float32 (..., 3, 3)."""
    u = torch.as_tensor(up, dtype=torch.float32)
    u = u / u.norm()
    F = 2.0 * torch.outer(u, u) - torch.eye(3)
    return torch.as_tensor(rotations, dtype=torch.float32) @ F


@torch.no_grad()
def view_twin_scores(feature_maps: torch.Tensor, rotations, mesh_ids, mesh_features: torch.Tensor,
                     vertices: torch.Tensor, camera, up=UP) -> tuple[np.ndarray, np.ndarray]:
    """Render-and-compare scores of each view at its own pose and at its front/back twin, against its own mesh.

    Args:
        feature_maps: (N, d, h, w) float, the encoder's maps of the views (eval mode).
        rotations: (N, 3, 3) mesh → camera; mesh_ids: (N,) int, each view's mesh.
        mesh_features: (Y, K, d) unit rows; vertices: (K, 3) the shared icosphere; camera: the VirtualCamera.
    Returns:
        (own (N,), twin (N,)) float32: mean similarity over the visible vertices (meshpose.inference.scoring, the
        score the pose search ranks by).
    """
    R = torch.as_tensor(rotations, dtype=torch.float32)
    both = torch.stack([R, twin_rotations(R, up)], 1)                       # (N, 2, 3, 3)
    ids = torch.as_tensor(mesh_ids, dtype=torch.long)
    h, w = feature_maps.shape[-2:]
    verts = torch.as_tensor(vertices, dtype=torch.float32).cpu()
    normals = proxy_normals(verts)  # once for all views, not inside score_rotations per view
    scores = np.zeros((len(R), 2), np.float32)
    for j in range(len(R)):
        flat = padded_similarity(feature_maps[j].float().cpu(), mesh_features[ids[j]].float().cpu())
        scores[j] = score_rotations(flat, (h, w), verts, both[j], camera, normals).numpy()
    return scores[:, 0], scores[:, 1]

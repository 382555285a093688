"""How much each generated view counts in training: less the farther it lies from its input camera.

Zero-1-to-3's novel views get worse as the viewpoint change grows — its authors report lower fidelity for large
changes, and its users report 180° front/back (Janus) flips and invented far sides on cars; the unseen side is
a guess. The paper trains all 84 views alike. With ``train.far_view_weight`` = w < 1 a view at azimuth change
Δaz from its input camera weighs

    w(Δaz) = w + (1 − w) · cos²(Δaz / 2)

— 1 at the input camera, (1 + w) / 2 at ±90°, w opposite it — smoothly, with no threshold to tune to one
generator's failure rate. The weight scales the view's share of the contrastive loss and of the neural mesh's
momentum update (``meshpose.model.trainer``), so an instance's far side is learned more from the other
instances that were photographed from there.
"""

from __future__ import annotations

import numpy as np

__all__ = ["far_view_weights"]


def far_view_weights(delta_azimuth_deg, far_weight: float) -> np.ndarray:
    """(N,) float32 view weights in [far_weight, 1] of views at (N,) azimuth changes Δaz (degrees, any wrap) from
    their input camera; ``far_weight`` in [0, 1] is the weight opposite it (1 = every view weighs 1)."""
    if not 0.0 <= far_weight <= 1.0:
        raise ValueError(f"far_weight must lie in [0, 1], got {far_weight}")
    daz = np.radians(np.asarray(delta_azimuth_deg, np.float64).reshape(-1))
    # cos²(Δaz/2) as (1 + cos Δaz)/2: exactly 0 opposite the input camera, so a far weight of 0 leaves those out
    return (far_weight + (1.0 - far_weight) * (1.0 + np.cos(daz)) / 2.0).astype(np.float32)

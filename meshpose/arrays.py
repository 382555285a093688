"""Array-library helpers shared by layers that must not import each other (geometry below inference)."""

from __future__ import annotations

import numpy as np
from array_api_compat import is_torch_array

__all__ = ["to_numpy"]


def to_numpy(x) -> np.ndarray:
    """A numpy or torch array (any device) → numpy array on the CPU (no copy for numpy input)."""
    if is_torch_array(x):
        return x.detach().cpu().numpy()
    return np.asarray(x)

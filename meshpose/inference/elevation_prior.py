"""The search's elevation prior (an improvement over the paper): photos of a category are taken from a narrow band
of elevations, and the training photos say which.

Every merged training instance's input photo has a pose in the model's frame without any annotation: the input
camera of its own view set (train's orbit calibration gives its elevation and roll in the upright instance frame),
turned into the category frame by the merge's alignment. Their elevations span the band the category's photos
come from. A hypothesis whose camera lies outside that band is penalised in proportion to how far outside it
lies:

    prior(R) = −weight · max(0, low − e(R), e(R) − high),    e(R) = arcsin(R₃₃) (radians),
    low, high = mean ∓ sigmas · std of the photos' elevations.

The photos' elevations are the calibration's estimates, noisy and with outliers, so the band is their mean ± a
multiple of their spread rather than their extremes (± 0, 5 or 10°, which gained less). How wide depends on how the
test photos are taken: the synthetic world draws its training photos from −10…40° and its evaluation photos from
0…30°, which favours a narrow band (1 standard deviation scored best on its validation split and lost on a
validation split drawn at the training photos' elevations); 1.5 standard deviations gains on both
(BENCHMARKS.md, "an elevation prior").

The neural mesh is a sphere and its features alone often cannot tell a camera 20° above the car from one 20°
below it (the hard world's worst seed puts most of its misses' cameras 25–63° below the truth, BENCHMARKS.md).
The prior is learned from the same unannotated photos the model is, so it holds wherever the test photos are
taken like the training photos. Numpy only, so the exported estimator runs the same code.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from meshpose.geometry.pose import rotmat_to_elevation

__all__ = ["ElevationPrior"]


@dataclass(frozen=True)
class ElevationPrior:
    """A hinge penalty on a hypothesis's camera elevation outside [low, high] (radians).

    Attributes:
        low, high: the band's ends, radians (low ≤ high). weight: score units per radian outside the band (> 0).
    """

    low: float
    high: float
    weight: float

    @classmethod
    def from_photos(cls, photo_rotations: np.ndarray | None, weight: float, sigmas: float
                    ) -> ElevationPrior | None:
        """The prior of the training photos' cameras, (M, 3, 3) model frame → camera: the band is their
        elevations' mean ± ``sigmas`` standard deviations. None when ``weight`` is 0 or there are fewer than two
        photos (the search then runs without it)."""
        if weight <= 0 or photo_rotations is None or len(photo_rotations) < 2:
            return None
        e = rotmat_to_elevation(np.asarray(photo_rotations, np.float64))
        half = sigmas * float(e.std())
        return cls(float(e.mean() - half), float(e.mean() + half), float(weight))

    def __call__(self, rotations: np.ndarray) -> np.ndarray:
        """(n, 3, 3) model frame → camera → (n,) float64 ≤ 0, the score each pose's elevation adds."""
        e = rotmat_to_elevation(np.asarray(rotations, np.float64).reshape(-1, 3, 3))
        outside = np.maximum(0.0, np.maximum(self.low - e, e - self.high))
        return -self.weight * outside

"""The Python API of a trained model: ``PoseEstimator.load(dir).predict(image) -> list[PoseHypothesis]``.

    from pipeline.api import PoseEstimator
    est = PoseEstimator.load("artifacts/merge")
    hyps = est.predict("photo.png", top_k=3)      # best first: .rotation (3, 3), .azimuth/.elevation/.theta
                                                  # (radians), .score
    pred = est.estimate("photo.png")              # the same, plus the crop and the RGB image used
    picture = est.overlay(pred.image, pred.hypotheses[0], pred.crop)   # (H, W, 3) uint8 RGB

See :mod:`meshpose.inference.predictor` for the frames (the learned category frame vs. a data set's object frame:
``alignment``) and the overlay, and :mod:`meshpose.inference.locate` for how the object is found and cropped.
"""

from __future__ import annotations

from meshpose.inference.locate import CropInfo, ObjectNotFoundError
from meshpose.inference.predictor import PoseEstimator, Prediction, SearchSettings
from meshpose.inference.search import PoseHypothesis

__all__ = ["PoseEstimator", "PoseHypothesis", "Prediction", "CropInfo", "ObjectNotFoundError", "SearchSettings"]

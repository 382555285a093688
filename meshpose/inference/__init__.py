"""Pose inference with a trained category model: the one way from an image to pose hypotheses.

- ``model``: a trained category model on disk (encoder + neural mesh + camera settings) — save and load.
- ``grid``, ``scoring``, ``refine``, ``search``: the fast render-and-compare search (precomputed pose grid,
  vertex-sampled similarity, coarse-to-fine with batched gradient refinement).
- ``reference``: the NeMo-style rasterised search, kept as the reference the fast one is measured against.
- ``predictor``: :class:`~meshpose.inference.predictor.PoseEstimator` — locate, crop (with a fit search),
  search (fast | reference), top-k — behind evaluate, ``pipeline predict``, the Python API and the benchmarks.

Submodules are imported where used; this package imports nothing at load.
"""

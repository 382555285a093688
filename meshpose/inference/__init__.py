"""Pose inference with a trained category model: the one way from an image to pose hypotheses.

- ``model``: a trained category model on disk (encoder + neural mesh + camera settings) — save and load.
- ``grid``, ``scoring``, ``gather``, ``refine``, ``search``: the fast render-and-compare search (precomputed pose
  grid, vertex-sampled similarity, coarse-to-fine with batched gradient refinement). ``gather`` and ``search``
  run in the array library of the feature map — torch, or numpy for the exported estimator — and import neither.
- ``reference``: the NeMo-style rasterised search, kept as the reference the fast one is measured against.
- ``predictor``: :class:`~meshpose.inference.predictor.PoseEstimator` — locate, crop (with a fit search),
  search (fast | reference), top-k, the one-photo alignment — behind evaluate, ``pipeline predict``, ``pipeline
  align``, the Python API and the benchmarks.
- ``exported``: the estimator exported to ONNX + NPZ (``pipeline export estimator``), read and run without torch.

Submodules are imported where used; this package imports nothing at load.
"""

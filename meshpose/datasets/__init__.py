"""Readers of real data sets, in the project's pose conventions (docs/ARCHITECTURE.md); no workspace layout here.

- :mod:`meshpose.datasets.pascal3d`: PASCAL3D+ ``record`` annotations (.mat), Image_sets lists, object crops.
- :mod:`meshpose.datasets.kitti`: KITTI object labels and calibration, the virtual camera looking at each car.
- :mod:`meshpose.datasets.folder`: a folder of the user's images with an optional CSV of boxes.

The submodules are imported on demand (scipy is only needed for PASCAL3D+).
"""

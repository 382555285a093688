"""The learning core: encoder Φ, neural meshes, their losses, the joint trainer, and the algorithms built on them.

Modules: ``resnet`` (torchvision-layout backbones), ``encoder`` (Φ), ``camera`` (the shared virtual camera),
``neural_mesh`` (icosphere meshes, visibility, momentum update, vertex sampling), ``losses`` (contrastive and
background losses, clutter bank), ``augment`` and ``backgrounds`` (label-preserving augmentation), ``trainer``
(the training loop), ``orbit_calibration`` and ``visual_hull`` (each view set's input camera from its
silhouettes), ``sphere_features``, ``alignment``, ``flip_labels`` and ``merge`` (merging instance meshes into a
category mesh), ``supervised`` (the pose-classifier baseline). Submodules are imported where used.
"""

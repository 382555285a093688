"""The catalog: typed readers of what the stages wrote, so that a stage reads its inputs without knowing (or
importing) the stage that made them.

Every reader takes the :class:`~stages.base.Workspace` and returns validated rows or typed objects; the file
layout lives here and in ``schemas``. Readers of hidden ground truth (``artifacts/prepare/hidden/``) say so in
their name or docstring: train and merge never call them (a test proves it with an audit hook); generate's
emulator, upper_bound, evaluate and the few-shot protocol's k annotations do.

Modules (import the one you read, so a stage's code deps are only what it reads): ``views`` (view sets),
``training_views`` (views with their training rotations, train's calibration), ``models`` (instance meshes,
category-model folders), ``images`` (prepare's and segment's tables), ``truth`` (hidden ground truth),
``test_split`` (the test set as a typed object), ``configs`` (the configs stages ran with).
"""

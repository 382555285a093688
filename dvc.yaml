# Generated from stages/registry.py by `pipeline dag --write` (`pipeline run` regenerates it when
# the registry changes): do not edit by hand. Repository flavour: each stage depends on its code.
stages:
  prepare:
    desc: unannotated images (+ hidden ground truth) from the configured source
    cmd: pipeline stage prepare
    deps:
    - meshpose/__init__.py
    - meshpose/backends/__init__.py
    - meshpose/backends/crop.py
    - meshpose/datasets/__init__.py
    - meshpose/datasets/folder.py
    - meshpose/datasets/kitti.py
    - meshpose/datasets/pascal3d.py
    - meshpose/geometry/__init__.py
    - meshpose/geometry/pose.py
    - meshpose/imageio.py
    - meshpose/parallel.py
    - meshpose/progress.py
    - meshpose/render/__init__.py
    - meshpose/render/rasterizer.py
    - meshpose/render/shading.py
    - meshpose/synth/__init__.py
    - meshpose/synth/appearance.py
    - meshpose/synth/emulator.py
    - meshpose/synth/mesh_folder.py
    - meshpose/synth/photo.py
    - meshpose/synth/scene.py
    - meshpose/synth/shape_augment.py
    - meshpose/synth/shapes.py
    - meshpose/synth/world.py
    - schemas/__init__.py
    - schemas/common.py
    - schemas/evaluate.py
    - schemas/io.py
    - schemas/manifest.py
    - schemas/npz.py
    - schemas/parquet.py
    - schemas/prepare.py
    - stages/__init__.py
    - stages/base.py
    - stages/prepare.py
    - stages/prepare_datasets.py
    - stages/registry.py
    params:
    - base
    - prepare
    outs:
    - artifacts/prepare
  segment:
    desc: segment each object and crop it centred on white
    cmd: pipeline stage segment
    deps:
    - artifacts/prepare
    - meshpose/__init__.py
    - meshpose/backends/__init__.py
    - meshpose/backends/crop.py
    - meshpose/backends/onnx_session.py
    - meshpose/backends/segment.py
    - meshpose/backends/shadow.py
    - meshpose/imageio.py
    - meshpose/parallel.py
    - meshpose/progress.py
    - schemas/__init__.py
    - schemas/common.py
    - schemas/evaluate.py
    - schemas/io.py
    - schemas/manifest.py
    - schemas/npz.py
    - schemas/parquet.py
    - schemas/prepare.py
    - schemas/segment.py
    - stages/__init__.py
    - stages/base.py
    - stages/registry.py
    - stages/segment.py
    params:
    - base
    - segment
    outs:
    - artifacts/segment
  generate:
    desc: novel views per object (Zero-1-to-3 ONNX or the emulator)
    cmd: pipeline stage generate
    deps:
    - artifacts/prepare
    - artifacts/segment
    - meshpose/__init__.py
    - meshpose/backends/__init__.py
    - meshpose/backends/ddim.py
    - meshpose/backends/onnx_session.py
    - meshpose/backends/zero123.py
    - meshpose/geometry/__init__.py
    - meshpose/geometry/pose.py
    - meshpose/geometry/views.py
    - meshpose/parallel.py
    - meshpose/progress.py
    - meshpose/render/__init__.py
    - meshpose/render/rasterizer.py
    - meshpose/render/shading.py
    - meshpose/synth/__init__.py
    - meshpose/synth/appearance.py
    - meshpose/synth/emulator.py
    - meshpose/synth/mesh_folder.py
    - meshpose/synth/photo.py
    - meshpose/synth/scene.py
    - meshpose/synth/shape_augment.py
    - meshpose/synth/shapes.py
    - meshpose/synth/world.py
    - schemas/__init__.py
    - schemas/common.py
    - schemas/evaluate.py
    - schemas/generate.py
    - schemas/io.py
    - schemas/manifest.py
    - schemas/npz.py
    - schemas/parquet.py
    - schemas/prepare.py
    - schemas/segment.py
    - stages/__init__.py
    - stages/base.py
    - stages/catalog/__init__.py
    - stages/catalog/images.py
    - stages/catalog/truth.py
    - stages/generate.py
    - stages/registry.py
    params:
    - base
    - generate
    outs:
    - artifacts/generate
  superres:
    desc: upsample the view sets (Real-ESRGAN ONNX or Lanczos)
    cmd: pipeline stage superres
    deps:
    - artifacts/generate
    - meshpose/__init__.py
    - meshpose/backends/__init__.py
    - meshpose/backends/onnx_session.py
    - meshpose/backends/superres.py
    - meshpose/parallel.py
    - meshpose/progress.py
    - schemas/__init__.py
    - schemas/common.py
    - schemas/evaluate.py
    - schemas/generate.py
    - schemas/io.py
    - schemas/manifest.py
    - schemas/npz.py
    - schemas/parquet.py
    - stages/__init__.py
    - stages/base.py
    - stages/registry.py
    - stages/superres.py
    params:
    - base
    - superres
    outs:
    - artifacts/superres
  train:
    desc: one neural mesh per instance with a shared contrastive encoder
    cmd: pipeline stage train
    deps:
    - artifacts/superres
    - artifacts/segment
    - meshpose/__init__.py
    - meshpose/arrays.py
    - meshpose/checkpoints.py
    - meshpose/geometry/__init__.py
    - meshpose/geometry/pose.py
    - meshpose/geometry/proxy.py
    - meshpose/geometry/so3.py
    - meshpose/geometry/torch_pose.py
    - meshpose/geometry/views.py
    - meshpose/inference/__init__.py
    - meshpose/inference/feature_mask.py
    - meshpose/inference/gather.py
    - meshpose/inference/grid.py
    - meshpose/inference/model.py
    - meshpose/inference/refine.py
    - meshpose/inference/scoring.py
    - meshpose/inference/search.py
    - meshpose/model/__init__.py
    - meshpose/model/alignment.py
    - meshpose/model/augment.py
    - meshpose/model/backgrounds.py
    - meshpose/model/camera.py
    - meshpose/model/encoder.py
    - meshpose/model/flip_labels.py
    - meshpose/model/losses.py
    - meshpose/model/merge.py
    - meshpose/model/neural_mesh.py
    - meshpose/model/orbit_calibration.py
    - meshpose/model/resnet.py
    - meshpose/model/sphere_features.py
    - meshpose/model/trainer.py
    - meshpose/model/view_augmenter.py
    - meshpose/model/view_check.py
    - meshpose/model/view_weights.py
    - meshpose/model/visual_hull.py
    - meshpose/parallel.py
    - meshpose/progress.py
    - meshpose/render/__init__.py
    - meshpose/render/rasterizer.py
    - meshpose/render/shading.py
    - schemas/__init__.py
    - schemas/common.py
    - schemas/evaluate.py
    - schemas/generate.py
    - schemas/io.py
    - schemas/manifest.py
    - schemas/merge.py
    - schemas/model.py
    - schemas/npz.py
    - schemas/parquet.py
    - schemas/prepare.py
    - schemas/segment.py
    - schemas/train.py
    - stages/__init__.py
    - stages/base.py
    - stages/catalog/__init__.py
    - stages/catalog/images.py
    - stages/catalog/training_views.py
    - stages/catalog/views.py
    - stages/registry.py
    - stages/train.py
    params:
    - base
    - train
    outs:
    - artifacts/train
  merge:
    desc: align and merge the instance meshes into one category model
    cmd: pipeline stage merge
    deps:
    - artifacts/train
    - artifacts/superres
    - artifacts/segment
    - meshpose/__init__.py
    - meshpose/arrays.py
    - meshpose/checkpoints.py
    - meshpose/geometry/__init__.py
    - meshpose/geometry/pose.py
    - meshpose/geometry/proxy.py
    - meshpose/geometry/so3.py
    - meshpose/geometry/torch_pose.py
    - meshpose/geometry/views.py
    - meshpose/inference/__init__.py
    - meshpose/inference/feature_mask.py
    - meshpose/inference/gather.py
    - meshpose/inference/grid.py
    - meshpose/inference/model.py
    - meshpose/inference/refine.py
    - meshpose/inference/scoring.py
    - meshpose/inference/search.py
    - meshpose/model/__init__.py
    - meshpose/model/alignment.py
    - meshpose/model/augment.py
    - meshpose/model/backgrounds.py
    - meshpose/model/camera.py
    - meshpose/model/encoder.py
    - meshpose/model/flip_labels.py
    - meshpose/model/foreground_head.py
    - meshpose/model/hull_alignment.py
    - meshpose/model/losses.py
    - meshpose/model/merge.py
    - meshpose/model/neural_mesh.py
    - meshpose/model/orbit_calibration.py
    - meshpose/model/resnet.py
    - meshpose/model/sphere_features.py
    - meshpose/model/trainer.py
    - meshpose/model/view_augmenter.py
    - meshpose/model/view_check.py
    - meshpose/model/view_weights.py
    - meshpose/model/visual_hull.py
    - meshpose/parallel.py
    - meshpose/progress.py
    - meshpose/render/__init__.py
    - meshpose/render/rasterizer.py
    - meshpose/render/shading.py
    - schemas/__init__.py
    - schemas/common.py
    - schemas/evaluate.py
    - schemas/generate.py
    - schemas/io.py
    - schemas/manifest.py
    - schemas/merge.py
    - schemas/model.py
    - schemas/npz.py
    - schemas/parquet.py
    - schemas/prepare.py
    - schemas/segment.py
    - schemas/train.py
    - stages/__init__.py
    - stages/base.py
    - stages/catalog/__init__.py
    - stages/catalog/images.py
    - stages/catalog/models.py
    - stages/catalog/training_views.py
    - stages/catalog/views.py
    - stages/merge.py
    - stages/registry.py
    params:
    - base
    - train
    - merge
    outs:
    - artifacts/merge
  upper_bound:
    desc: 'the same training on exact views with true poses: the bound of every result'
    cmd: pipeline stage upper_bound
    deps:
    - artifacts/prepare
    - artifacts/segment
    - artifacts/generate
    - artifacts/superres
    - meshpose/__init__.py
    - meshpose/arrays.py
    - meshpose/backends/__init__.py
    - meshpose/backends/onnx_session.py
    - meshpose/backends/superres.py
    - meshpose/checkpoints.py
    - meshpose/geometry/__init__.py
    - meshpose/geometry/pose.py
    - meshpose/geometry/proxy.py
    - meshpose/geometry/so3.py
    - meshpose/geometry/torch_pose.py
    - meshpose/inference/__init__.py
    - meshpose/inference/feature_mask.py
    - meshpose/inference/gather.py
    - meshpose/inference/grid.py
    - meshpose/inference/model.py
    - meshpose/inference/refine.py
    - meshpose/inference/scoring.py
    - meshpose/inference/search.py
    - meshpose/model/__init__.py
    - meshpose/model/augment.py
    - meshpose/model/backgrounds.py
    - meshpose/model/camera.py
    - meshpose/model/encoder.py
    - meshpose/model/foreground_head.py
    - meshpose/model/losses.py
    - meshpose/model/neural_mesh.py
    - meshpose/model/orbit_calibration.py
    - meshpose/model/resnet.py
    - meshpose/model/trainer.py
    - meshpose/model/view_augmenter.py
    - meshpose/model/view_check.py
    - meshpose/model/view_weights.py
    - meshpose/model/visual_hull.py
    - meshpose/parallel.py
    - meshpose/progress.py
    - meshpose/render/__init__.py
    - meshpose/render/rasterizer.py
    - meshpose/render/shading.py
    - meshpose/synth/__init__.py
    - meshpose/synth/emulator.py
    - meshpose/synth/mesh_folder.py
    - meshpose/synth/scene.py
    - meshpose/synth/shapes.py
    - schemas/__init__.py
    - schemas/common.py
    - schemas/evaluate.py
    - schemas/generate.py
    - schemas/io.py
    - schemas/manifest.py
    - schemas/merge.py
    - schemas/model.py
    - schemas/npz.py
    - schemas/parquet.py
    - schemas/prepare.py
    - schemas/segment.py
    - schemas/train.py
    - stages/__init__.py
    - stages/base.py
    - stages/catalog/__init__.py
    - stages/catalog/configs.py
    - stages/catalog/images.py
    - stages/catalog/truth.py
    - stages/catalog/views.py
    - stages/registry.py
    - stages/upper_bound.py
    params:
    - base
    - train
    - upper_bound
    outs:
    - artifacts/upper_bound
  evaluate:
    desc: render-and-compare pose estimation on the test split, each protocol's model scored
    cmd: pipeline stage evaluate
    deps:
    - artifacts/merge
    - artifacts/upper_bound
    - artifacts/segment
    - artifacts/prepare
    - meshpose/__init__.py
    - meshpose/arrays.py
    - meshpose/backends/__init__.py
    - meshpose/backends/crop.py
    - meshpose/backends/onnx_export.py
    - meshpose/backends/onnx_session.py
    - meshpose/backends/segment.py
    - meshpose/backends/shadow.py
    - meshpose/checkpoints.py
    - meshpose/geometry/__init__.py
    - meshpose/geometry/pose.py
    - meshpose/geometry/proxy.py
    - meshpose/geometry/so3.py
    - meshpose/geometry/torch_pose.py
    - meshpose/imageio.py
    - meshpose/inference/__init__.py
    - meshpose/inference/crop_consensus.py
    - meshpose/inference/elevation_prior.py
    - meshpose/inference/exported.py
    - meshpose/inference/feature_mask.py
    - meshpose/inference/gather.py
    - meshpose/inference/grid.py
    - meshpose/inference/locate.py
    - meshpose/inference/model.py
    - meshpose/inference/predictor.py
    - meshpose/inference/reference.py
    - meshpose/inference/refine.py
    - meshpose/inference/scoring.py
    - meshpose/inference/search.py
    - meshpose/inference/silhouette.py
    - meshpose/metrics.py
    - meshpose/model/__init__.py
    - meshpose/model/augment.py
    - meshpose/model/backgrounds.py
    - meshpose/model/camera.py
    - meshpose/model/encoder.py
    - meshpose/model/losses.py
    - meshpose/model/neural_mesh.py
    - meshpose/model/resnet.py
    - meshpose/model/trainer.py
    - meshpose/model/view_augmenter.py
    - meshpose/model/view_check.py
    - meshpose/model/view_weights.py
    - meshpose/parallel.py
    - meshpose/progress.py
    - meshpose/render/__init__.py
    - meshpose/render/rasterizer.py
    - meshpose/render/shading.py
    - meshpose/viz.py
    - schemas/__init__.py
    - schemas/common.py
    - schemas/estimator.py
    - schemas/evaluate.py
    - schemas/io.py
    - schemas/manifest.py
    - schemas/merge.py
    - schemas/model.py
    - schemas/npz.py
    - schemas/parquet.py
    - schemas/prepare.py
    - schemas/segment.py
    - schemas/train.py
    - stages/__init__.py
    - stages/base.py
    - stages/catalog/__init__.py
    - stages/catalog/images.py
    - stages/catalog/models.py
    - stages/catalog/test_split.py
    - stages/evaluate.py
    - stages/evaluate_report.py
    - stages/registry.py
    params:
    - base
    - evaluate
    outs:
    - artifacts/evaluate
    metrics:
    - artifacts/metrics.json:
        cache: false
    plots:
    - artifacts/plots/errors.csv:
        cache: false
        x: image_id
        y: error_deg
        title: rotation error per test image
        x_label: image
        y_label: error (deg)
    - artifacts/plots/azimuth.csv:
        cache: false
        x: true_azimuth_deg
        y: predicted_azimuth_deg
        template: scatter
        title: 'azimuth: predicted vs true'
        x_label: true azimuth (deg)
        y_label: predicted azimuth (deg)

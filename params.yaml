# params.yaml: the stage Configs' defaults <- a preset <- `--set` overrides, written by `pipeline`.
# Edit values here or with `pipeline run --set section.key=value`; `pipeline run --preset NAME`
# rebuilds the file from a preset. Each DVC stage tracks `base` and its own section(s);
# none tracks `executor`, which changes where objects are computed, not what.
# preset: default
base:
  seed: 0
  category: car
  device: auto
  threads: 0
executor:
  kind: local
  ray_address: null
  actors: 0
prepare:
  source: synthetic
  root: null
  split: train
  train_shapes: procedural
  test_shapes: procedural
  validation_shapes: procedural
  eval_split: test
  looks: painted
  photo: rendered
  shape_width_sigma: 0.08
  shape_height_sigma: 0.1
  shape_deform: 0.03
  test_occlusion: 0
  num_train: 24
  num_test: 40
  num_validation: 120
  image_size: 256
  focal_px: 480.0
  distance: 3.0
  azimuth_deg: [0.0, 360.0]
  elevation_deg: [-10.0, 40.0]
  theta_deg: [-10.0, 10.0]
  test_elevation_deg: [0.0, 30.0]
  test_theta_deg: [-10.0, 10.0]
  background: white
  test_background: white
  max_faces: 2000
  decimation: cluster
  kitti_min_box_px: 40.0
  kitti_max_truncation: 0.15
  kitti_max_occlusion: 0
  kitti_split_file: null
  box_csv: null
  include_coarse: false
segment:
  backend: threshold
  test_backend: null
  encoder_path: null
  decoder_path: null
  crop_size: 256
  fit: 200
  min_area_fraction: 0.002
  remove_shadow: true
generate:
  backend: emulator
  num_views: 42
  view_grid: paper
  view_subset: spread
  image_size: 128
  model_dir: null
  steps: 50
  guidance_scale: 3.0
  sigma_azimuth_deg: 10.0
  sigma_elevation_deg: 5.0
  janus_p: 0.15
  orbit_tilt_sigma_deg: 10.0
  scale_drift: 0.05
  centre_drift: 0.02
  hallucination_p: 0.3
  hallucination_min_abs_daz_deg: 120.0
  blur_sigma_px: 0.6
  color_shift: 0.05
  texture_noise: 0.03
  drift_growth: 1.0
  detail_loss: 0.5
superres:
  backend: lanczos
  scale: 1
  model_path: null
  tile_size: 256
train:
  encoder: resnet_tiny
  encoder_weights: null
  d: 128
  stride: null
  image_size: 128
  camera_distance: 5.0
  camera_focal_px: null
  icosphere_subdivisions: 3
  icosphere_radius: 0.55
  proxy_height: 1.0
  epochs: 6
  batch_size: 16
  lr: 0.0005
  weight_decay: 0.0001
  lr_schedule: cosine
  lr_min_ratio: 0.05
  temperature: 0.07
  momentum: 0.9
  neighbour_radius: 0.1
  twin_negative_weight: 0.0
  clutter_per_image: 5
  clutter_bank_size: 2560
  clutter_weight: 0.005
  bg_weight: 0.1
  visibility: depth
  visibility_tau: 0.05
  visibility_render: image
  inplane_aug_deg: 15.0
  zoom_aug: 0.0
  color_jitter: 0.0
  paint_darken: 0.25
  far_view_weight: 1.0
  input_tone: linear
  background_aug: 0.25
  background_textures: 256
  foreground_head_steps: 300
  view_check: none
  view_check_after: 0.5
  input_photo: false
  seed: 0
  device: auto
  deterministic: true
  orbit_calibration: true
merge:
  strategy: robust
  tau_merge: 0.8
  num_rotations: 8000
  top_k: 3
  finetune_epochs: 10
  anchor: null
  hull_alignment: register
  level_frame: true
  hull_min_asymmetry: 0.03
upper_bound:
  enabled: true
evaluate:
  mode: fast
  azimuth_step_deg: 7.5
  elevation_deg: [-60.0, 75.0, 7.5]
  theta_deg: [-45.0, 45.0, 7.5]
  top_k: 3
  refine_steps: 30
  background_weight: 0.0
  reference_steps: 300
  silhouette_weight: 4.0
  silhouette_refine_iterations: 4
  elevation_prior_weight: 3.0
  elevation_prior_sigmas: 1.5
  feature_masks: true
  crop_background: photo
  box_centre_shifts_px: [-6.0, -3.0, 0.0, 3.0, 6.0]
  box_crop_choice: consensus
  box_consensus_temperature: 0.1
  box_consensus_radius_deg: 15.0
  box_pose_recrops: 0
  protocols: [zero_annotation, upper_bound]
  crop: known
  alignment: yaw
  max_images: null
  overlays: 6
few_shot:
  k: 7
  unannotated: true
  rescale: true
  epochs: null
supervised:
  azimuth_bins: 24
  elevation_bins: 18
  elevation_range_deg: [-90.0, 90.0]
  theta_bins: 18
  theta_range_deg: [-45.0, 45.0]
  k: 7
  data: views
  epochs: null
  rescale: true

data:
  format: null
  calib: null
  stride: 1
  max_frames: null
  long_side: 512
  multiple: 16
  colour_calib: null
model:
  name: sensor
  checkpoint: null
  priors: cond
  precision: auto
  weights_dtype: auto
  compile: false
icp:
  iterations:
  - 10
  - 6
  - 4
  source_stride: 2
  converged: 0.0003
  huber: 0.05
  gate: 0.07
  depth_max: 6.0
  normal_filter: 5
  normal_sigma: 0.05
  max_cost_rise: 0.05
  cost_floor: 0.0001
  min_inlier_fraction: 0.3
  target: keyframe
  model_keyframes: 3
feature_pose:
  when: suspect
  agree_px: 20.0
  min_inliers: 20
  unverified_min_overlap: 0.5
  max_features: 1000
geometry_pose:
  enabled: true
  voxel: 0.05
  depth_max: 4.0
  inlier_voxels: 1.5
  min_inliers: 100
  min_fitness: 0.3
  ransac_iterations: 5000
  weak_ratio: 0.01
  min_texture: 100
  nearby: 3
  nearby_min_overlap: 0.3
sites:
  scale: true
  scale_min_pixels: 50
  anchor: true
matching:
  max_iter: 10
  lambda_init: 1.0e-08
  converged: 1.0e-06
  max_distance: 0.1
tracking:
  init: constant_velocity
  sigma_pixel: 1.0
  sigma_log_depth: 10.0
  huber: 1.345
  max_iter: 50
  rel_cost_tol: 0.001
  step_tol: 0.001
  check_every: 5
  min_match_fraction: 0.05
  min_depth: 0.001
keyframes:
  min_overlap: 0.75
  omega_threshold: 0.333
  map_only: true
  map_only_omega: 0.45
  map_only_overlap: 0.9
  map_only_min_gap: 5
  map_only_max: 200
  map_only_seen: 0.9
  revisit: auto
  revisit_overlap: 0.85
  revisit_candidates: 2
  reinit_after_lost: 3
map:
  conf_threshold: 0.5
  voxel_size: 0.01
  depth_max: 6.0
  spill_after_mb: 2048.0
  spill_dir: null
tsdf:
  mesh_at_end: true
  voxel_size: 0.01
  trunc_voxels: 3.0
  depth_max: 4.0
  conf_threshold: 0.5
  weight_threshold: 0.5
  block_count: null
  clean: true
  decimate_to_faces: null
oracle:
  confidence: 2.0
  global_scale: 1.0
  scale_error: 0.0
  point_noise: 0.0
  outlier_fraction: 0.0
  outlier_distance: 0.5
  hole_fraction: 0.0
  seed: 0
hybrid:
  enabled: false
  every: 2
  kernel: torch
  normal_angle_deg: 30.0
  icp:
    iterations:
    - 6
    - 4
    - 3
    source_stride: 1
    converged: 0.0
    huber: 0.02
    gate: 0.1
    depth_max: 6.0
    normal_filter: 5
    normal_sigma: 0.05
    max_cost_rise: 0.05
    cost_floor: 0.0001
    min_inlier_fraction: 0.3
    target: keyframe
    model_keyframes: 3
backend:
  enabled: true
  mode: auto
  solve: auto
  scope: local
  scale: auto
  local_hops: 2
  global_px: 6.0
  redundant_px: 1.0
  redundant_hops: 3
  max_correspondences: null
  sigma_pixel: 1.0
  sigma_log_depth: 0.1
  huber: 1.345
  max_iter: 10
  step_tol: 1.0e-06
  cost_tol: 0.001
  q_min: 1.5
  confidence_map: null
  min_match_fraction: 0.25
  pixel_stride: null
  min_depth: 1.0e-06
  edge_chunk: 64
  chunk_correspondences: null
  solve_cache_mb: 256
  solve_on: auto
  dense_solve_max_dim: 4096
retrieval:
  enabled: true
  features: auto
  codebook: null
  k: 3
  min_score: null
  max_features: 300
  min_gap: 1
reloc:
  enabled: true
  min_match_fraction: 0.3
  strict: true
  recover_keyframes: 3
runtime:
  device: auto
  threads: null
  deterministic: true
  profile: false
source:
  prefetch: 4
  realtime: false
  color_topic: null
  depth_topic: null
resume:
  map: null
  window: 30
  on_fail: stop
  strict: false
viewer:
  max_rate_hz: 2.0
  points_per_keyframe: 20000
  image_stride: 4

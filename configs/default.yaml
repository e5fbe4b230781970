# pow3rmap defaults, every key. Presets name this file with 'base: default.yaml' and override a few keys.
# Regenerate with: pow3rmap config > configs/default.yaml
data:
  format: null
  calib: null
  stride: 1
  max_frames: null
  long_side: 512
  multiple: 16
model:
  name: sensor
  checkpoint: null
icp:
  iterations:
  - 10
  - 6
  - 4
  init: constant_velocity
  huber: 0.05
  gate: 0.07
  depth_max: 6.0
  normal_filter: 5
  normal_sigma: 0.05
  max_cost_rise: 0.05
  min_inlier_fraction: 0.3
keyframes:
  min_overlap: 0.75
  reinit_after_lost: 3
map:
  conf_threshold: 0.5
  voxel_size: 0.01
  depth_max: 6.0
runtime:
  device: auto
  threads: null


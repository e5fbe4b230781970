# The small panel CI runs: the bundled ICL-NUIM sample (its GT covers frames 0-4, the first five of the run)
# with the sensor front end, twice with different strides, and a sequence that fails on purpose is NOT here:
# tests add it. Run: pow3rmap eval panel panels/bundled.yaml --out panel_out
name: bundled
defaults:
  model: sensor
  dataset: ICL-NUIM sample
sequences:
  - name: icl_sample
    path: ../../data/sample_icl_livingroom1
    gt: trajectory.log
    set: ["data.max_frames=10"]
  - name: icl_sample_stride2
    path: ../../data/sample_icl_livingroom1
    gt: trajectory.log
    stride: 2
    set: ["data.max_frames=5"]

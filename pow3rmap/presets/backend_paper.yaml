# The paper's backend schedule (Sec. III-E): a global solve over every edge after every keyframe, an edge for
# every verified loop candidate, every correspondence of the pixel grid. The shipped default bounds the work per
# keyframe instead (local solves, a global one only for a loop the current poses do not explain, redundant
# candidates skipped, 1024 correspondences per edge direction); README "Performance" compares the two.
# The ablation presets (ablation/) build on this file, as the paper's Table IV was run.
base: default.yaml
backend: {scope: global, solve: every_keyframe, redundant_hops: 0, max_correspondences: 0}

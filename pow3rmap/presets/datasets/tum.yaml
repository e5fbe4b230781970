# TUM RGB-D (fr1 panel): every 2nd frame, as in MASt3R-SLAM's protocol; calibration from the stamps.
base: ../default.yaml
model: {name: pow3r}
data: {stride: 2, format: tum}

# 7-Scenes: every 2nd frame; the depth camera's calibration (configs/calib/7scenes.yaml).
# Colour→depth registration (paper Sec. IV) is not available yet (README).
base: ../default.yaml
model: {name: pow3r}
data: {stride: 2, format: 7scenes, calib: ../calib/7scenes.yaml}

# 7-Scenes: every 2nd frame; the depth camera's calibration (calib/7scenes.yaml).
# Colour is not registered to depth in 7-Scenes: give your colour camera's calibration (colour fx fy cx cy,
# radial distortion, and the depth-colour translation; the paper uses a 2.7 cm baseline) with
# --colour-calib FILE or data.colour_calib, and colour is resampled into the depth camera (paper Sec. IV).
base: ../default.yaml
model: {name: pow3r}
data: {stride: 2, format: 7scenes, calib: ../calib/7scenes.yaml}

# Microsoft 7-Scenes (Kinect v1, 640x480): the dataset's published depth-camera intrinsics.
# Colour is not registered to depth in 7-Scenes: pass the colour camera's calibration with --colour-calib
# (see datasets/7scenes.yaml) and colour is resampled into the depth camera (pow3rmap.io.registration).
fx: 585.0
fy: 585.0
cx: 320.0
cy: 240.0
depth_scale: 1000.0   # millimetres

# Microsoft 7-Scenes (Kinect v1, 640x480): the dataset's published depth-camera intrinsics.
# Colour is not registered to depth in 7-Scenes; use with care until colour->depth registration lands.
fx: 585.0
fy: 585.0
cx: 320.0
cy: 240.0
depth_scale: 1000.0   # millimetres

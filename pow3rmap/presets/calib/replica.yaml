# Replica as rendered for NICE-SLAM (1200x680): the published camera of that rendering.
fx: 600.0
fy: 600.0
cx: 599.5
cy: 339.5
depth_scale: 6553.5

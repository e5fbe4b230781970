# Augmented ICL-NUIM / Redwood / Open3D sample renderings (640x480), as the bundled sample uses.
fx: 525.0
fy: 525.0
cx: 319.5
cy: 239.5
depth_scale: 1000.0

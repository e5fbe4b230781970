# Augmented ICL-NUIM livingroom1 (Open3D / Redwood rendering): pinhole, no distortion.
fx: 525.0
fy: 525.0
cx: 319.5
cy: 239.5
depth_scale: 1000.0   # PNG value per metre
depth_noise: uniform   # rendered without sensor noise: every reading counts alike

# ICL-NUIM (original renderings, TUM-style PNGs, 640x480). fy is negative: with ICL's published
# poses the image y axis must be flipped (checked on icl_nuim_lr_kt0_5frames, see its README).
fx: 481.2
fy: -480.0
cx: 319.5
cy: 239.5
depth_scale: 5000.0

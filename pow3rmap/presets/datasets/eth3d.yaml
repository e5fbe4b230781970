# ETH3D-SLAM: every frame (fast motion, as MASt3R-SLAM), relocalisation accepts if any candidate passes.
base: ../default.yaml
model: {name: pow3r}
data: {stride: 1, format: eth3d}
reloc: {strict: false}

# Paper Table IV, row L6.
# The default minus cond: depth reaches only the scale and anchor sites.
base: ../backend_paper.yaml
model: {name: pow3r, priors: intrinsics}
sites: {scale: true, anchor: true}

# Paper Table IV, row L7.
# Scale only: no cond, no anchor.
base: ../backend_paper.yaml
model: {name: pow3r, priors: intrinsics}
sites: {scale: true, anchor: false}

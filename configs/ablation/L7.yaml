# Paper Table IV, row L7.
# Scale only: no cond, no anchor.
base: ../default.yaml
model: {name: pow3r, priors: intrinsics}
sites: {scale: true, anchor: false}

# Paper Table IV, row L3.
# L2 + cond (sensor depth conditions the network).
base: ../backend_paper.yaml
model: {name: pow3r, priors: cond}
sites: {scale: false, anchor: false}

# Paper Table IV, row L1.
# Pow3R with no priors; no depth site (images only).
base: ../backend_paper.yaml
model: {name: pow3r, priors: none}
sites: {scale: false, anchor: false}

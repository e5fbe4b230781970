# Paper Table IV, row L2.
# L1 + intrinsics (the ray image of K).
base: ../backend_paper.yaml
model: {name: pow3r, priors: intrinsics}
sites: {scale: false, anchor: false}

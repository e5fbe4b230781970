# Paper Table IV, row L4.
# L3 + scale (every pass made metric against the sensor, Eq. 1).
base: ../backend_paper.yaml
model: {name: pow3r, priors: cond}
sites: {scale: true, anchor: false}

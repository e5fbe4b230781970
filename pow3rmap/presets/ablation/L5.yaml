# Paper Table IV, row L5.
# L4 + anchor: the shipped default (def.).
base: ../backend_paper.yaml
model: {name: pow3r, priors: cond}
sites: {scale: true, anchor: true}

# Paper Table IV, row L5.
# L4 + anchor: the shipped default (def.).
base: ../default.yaml
model: {name: pow3r, priors: cond}
sites: {scale: true, anchor: true}

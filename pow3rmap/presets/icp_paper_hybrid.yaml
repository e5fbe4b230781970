# The paper's hybrid-mode ICP settings (Sec. III-G): 3 levels with 6/4/3 iterations, Huber 2 cm, gate 10 cm.
# The sensor front end's defaults differ (10/6/4, 5 cm, 7 cm): measured on TUM fr1/rpy at stride 2 they give
# 1.1 cm SE3 ATE against 2.8 cm with these (README, Performance).
base: default.yaml
icp:
  iterations: [6, 4, 3]
  huber: 0.02
  gate: 0.10

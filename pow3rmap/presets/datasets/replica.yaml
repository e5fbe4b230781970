# Replica (NICE-SLAM renders): every 2nd frame, its pinhole calibration.
base: ../default.yaml
model: {name: pow3r}
data: {stride: 2, format: replica, calib: ../calib/replica.yaml}

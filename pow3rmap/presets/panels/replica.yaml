# The paper's Replica panel (8 NICE-SLAM renders), every 2nd frame (datasets/replica.yaml); Chamfer
# against the paper's reference (GT depth of every 20th frame at its GT pose, culled at 8 m).
# Expected layout: <root>/<scene>/results/{frameXXXXXX.jpg,depthXXXXXX.png} and <root>/<scene>/traj.txt
# (NICE-SLAM's download). root is relative to this file; or --root DIR.
name: replica
root: ../../../../datasets/replica
defaults:
  model: pow3r
  dataset: Replica
  config: ../datasets/replica.yaml
  reference: gt-depth
sequences:
  - name: room0
    path: room0
  - name: room1
    path: room1
  - name: room2
    path: room2
  - name: office0
    path: office0
  - name: office1
    path: office1
  - name: office2
    path: office2
  - name: office3
    path: office3
  - name: office4
    path: office4

# The paper's Replica panel (8 NICE-SLAM renders), every 2nd frame.
# Expected layout: datasets/ beside this repository (edit 'path' to your copy): replica/<sequence>.
name: replica
defaults:
  model: pow3r
  dataset: Replica
  config: ../datasets/replica.yaml
sequences:
  - name: room0
    path: ../../../datasets/replica/room0
  - name: room1
    path: ../../../datasets/replica/room1
  - name: room2
    path: ../../../datasets/replica/room2
  - name: office0
    path: ../../../datasets/replica/office0
  - name: office1
    path: ../../../datasets/replica/office1
  - name: office2
    path: ../../../datasets/replica/office2
  - name: office3
    path: ../../../datasets/replica/office3
  - name: office4
    path: ../../../datasets/replica/office4

# The paper's TUM RGB-D fr1 panel (9 sequences), every 2nd frame.
# Expected layout: datasets/ beside this repository (edit 'path' to your copy): tum/<sequence>.
name: tum_fr1
defaults:
  model: pow3r
  dataset: TUM RGB-D fr1
  config: ../datasets/tum.yaml
sequences:
  - name: rgbd_dataset_freiburg1_360
    path: ../../../datasets/tum/rgbd_dataset_freiburg1_360
    gt: groundtruth.txt
  - name: rgbd_dataset_freiburg1_desk
    path: ../../../datasets/tum/rgbd_dataset_freiburg1_desk
    gt: groundtruth.txt
  - name: rgbd_dataset_freiburg1_desk2
    path: ../../../datasets/tum/rgbd_dataset_freiburg1_desk2
    gt: groundtruth.txt
  - name: rgbd_dataset_freiburg1_floor
    path: ../../../datasets/tum/rgbd_dataset_freiburg1_floor
    gt: groundtruth.txt
  - name: rgbd_dataset_freiburg1_plant
    path: ../../../datasets/tum/rgbd_dataset_freiburg1_plant
    gt: groundtruth.txt
  - name: rgbd_dataset_freiburg1_room
    path: ../../../datasets/tum/rgbd_dataset_freiburg1_room
    gt: groundtruth.txt
  - name: rgbd_dataset_freiburg1_rpy
    path: ../../../datasets/tum/rgbd_dataset_freiburg1_rpy
    gt: groundtruth.txt
  - name: rgbd_dataset_freiburg1_teddy
    path: ../../../datasets/tum/rgbd_dataset_freiburg1_teddy
    gt: groundtruth.txt
  - name: rgbd_dataset_freiburg1_xyz
    path: ../../../datasets/tum/rgbd_dataset_freiburg1_xyz
    gt: groundtruth.txt

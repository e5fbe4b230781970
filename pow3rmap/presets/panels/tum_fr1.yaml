# The paper's TUM RGB-D fr1 panel (9 sequences), every 2nd frame (datasets/tum.yaml).
# Expected layout: <root>/rgbd_dataset_freiburg1_<name>/ as downloaded (rgb.txt, depth.txt, groundtruth.txt).
# root is relative to this file (datasets/ beside the repository); or pass --root DIR.
name: tum_fr1
root: ../../../../datasets/tum
defaults:
  model: pow3r
  dataset: TUM RGB-D fr1
  config: ../datasets/tum.yaml
sequences:
  - name: rgbd_dataset_freiburg1_360
    path: rgbd_dataset_freiburg1_360
    gt: groundtruth.txt
  - name: rgbd_dataset_freiburg1_desk
    path: rgbd_dataset_freiburg1_desk
    gt: groundtruth.txt
  - name: rgbd_dataset_freiburg1_desk2
    path: rgbd_dataset_freiburg1_desk2
    gt: groundtruth.txt
  - name: rgbd_dataset_freiburg1_floor
    path: rgbd_dataset_freiburg1_floor
    gt: groundtruth.txt
  - name: rgbd_dataset_freiburg1_plant
    path: rgbd_dataset_freiburg1_plant
    gt: groundtruth.txt
  - name: rgbd_dataset_freiburg1_room
    path: rgbd_dataset_freiburg1_room
    gt: groundtruth.txt
  - name: rgbd_dataset_freiburg1_rpy
    path: rgbd_dataset_freiburg1_rpy
    gt: groundtruth.txt
  - name: rgbd_dataset_freiburg1_teddy
    path: rgbd_dataset_freiburg1_teddy
    gt: groundtruth.txt
  - name: rgbd_dataset_freiburg1_xyz
    path: rgbd_dataset_freiburg1_xyz
    gt: groundtruth.txt

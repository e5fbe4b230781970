# ETH3D-SLAM: the 61 training sequences, every frame (datasets/eth3d.yaml: fast motion, as MASt3R-SLAM;
# non-strict relocalisation). The paper evaluates a 16-sequence subset of these that it does not list (it
# names planar_3, sofa_2 and repetitive among them); select one with --only a,b,c (AUC max = 0.5 x count).
# The paper's codebook used eight ETH3D training sequences, excluded from its evaluation.
# Expected layout: <root>/<sequence>/{rgb/,depth/,rgb.txt,depth.txt,calibration.txt,groundtruth.txt} as
# downloaded from eth3d.net/slam_datasets. root is relative to this file; or --root DIR.
name: eth3d_slam_training
root: ../../../../datasets/eth3d/training
defaults:
  model: pow3r
  dataset: ETH3D-SLAM
  config: ../datasets/eth3d.yaml
sequences:
  - name: cables_1
    path: cables_1
    gt: groundtruth.txt
  - name: cables_2
    path: cables_2
    gt: groundtruth.txt
  - name: cables_3
    path: cables_3
    gt: groundtruth.txt
  - name: camera_shake_1
    path: camera_shake_1
    gt: groundtruth.txt
  - name: camera_shake_2
    path: camera_shake_2
    gt: groundtruth.txt
  - name: camera_shake_3
    path: camera_shake_3
    gt: groundtruth.txt
  - name: ceiling_1
    path: ceiling_1
    gt: groundtruth.txt
  - name: ceiling_2
    path: ceiling_2
    gt: groundtruth.txt
  - name: desk_3
    path: desk_3
    gt: groundtruth.txt
  - name: desk_changing_1
    path: desk_changing_1
    gt: groundtruth.txt
  - name: einstein_1
    path: einstein_1
    gt: groundtruth.txt
  - name: einstein_2
    path: einstein_2
    gt: groundtruth.txt
  - name: einstein_dark
    path: einstein_dark
    gt: groundtruth.txt
  - name: einstein_flashlight
    path: einstein_flashlight
    gt: groundtruth.txt
  - name: einstein_global_light_changes_1
    path: einstein_global_light_changes_1
    gt: groundtruth.txt
  - name: einstein_global_light_changes_2
    path: einstein_global_light_changes_2
    gt: groundtruth.txt
  - name: einstein_global_light_changes_3
    path: einstein_global_light_changes_3
    gt: groundtruth.txt
  - name: kidnap_1
    path: kidnap_1
    gt: groundtruth.txt
  - name: kidnap_dark
    path: kidnap_dark
    gt: groundtruth.txt
  - name: large_loop_1
    path: large_loop_1
    gt: groundtruth.txt
  - name: mannequin_1
    path: mannequin_1
    gt: groundtruth.txt
  - name: mannequin_3
    path: mannequin_3
    gt: groundtruth.txt
  - name: mannequin_4
    path: mannequin_4
    gt: groundtruth.txt
  - name: mannequin_5
    path: mannequin_5
    gt: groundtruth.txt
  - name: mannequin_7
    path: mannequin_7
    gt: groundtruth.txt
  - name: mannequin_face_1
    path: mannequin_face_1
    gt: groundtruth.txt
  - name: mannequin_face_2
    path: mannequin_face_2
    gt: groundtruth.txt
  - name: mannequin_face_3
    path: mannequin_face_3
    gt: groundtruth.txt
  - name: mannequin_head
    path: mannequin_head
    gt: groundtruth.txt
  - name: motion_1
    path: motion_1
    gt: groundtruth.txt
  - name: planar_2
    path: planar_2
    gt: groundtruth.txt
  - name: planar_3
    path: planar_3
    gt: groundtruth.txt
  - name: plant_1
    path: plant_1
    gt: groundtruth.txt
  - name: plant_2
    path: plant_2
    gt: groundtruth.txt
  - name: plant_3
    path: plant_3
    gt: groundtruth.txt
  - name: plant_4
    path: plant_4
    gt: groundtruth.txt
  - name: plant_5
    path: plant_5
    gt: groundtruth.txt
  - name: plant_dark
    path: plant_dark
    gt: groundtruth.txt
  - name: plant_scene_1
    path: plant_scene_1
    gt: groundtruth.txt
  - name: plant_scene_2
    path: plant_scene_2
    gt: groundtruth.txt
  - name: plant_scene_3
    path: plant_scene_3
    gt: groundtruth.txt
  - name: reflective_1
    path: reflective_1
    gt: groundtruth.txt
  - name: repetitive
    path: repetitive
    gt: groundtruth.txt
  - name: sfm_bench
    path: sfm_bench
    gt: groundtruth.txt
  - name: sfm_garden
    path: sfm_garden
    gt: groundtruth.txt
  - name: sfm_house_loop
    path: sfm_house_loop
    gt: groundtruth.txt
  - name: sfm_lab_room_1
    path: sfm_lab_room_1
    gt: groundtruth.txt
  - name: sfm_lab_room_2
    path: sfm_lab_room_2
    gt: groundtruth.txt
  - name: sofa_1
    path: sofa_1
    gt: groundtruth.txt
  - name: sofa_2
    path: sofa_2
    gt: groundtruth.txt
  - name: sofa_3
    path: sofa_3
    gt: groundtruth.txt
  - name: sofa_4
    path: sofa_4
    gt: groundtruth.txt
  - name: sofa_dark_1
    path: sofa_dark_1
    gt: groundtruth.txt
  - name: sofa_dark_2
    path: sofa_dark_2
    gt: groundtruth.txt
  - name: sofa_dark_3
    path: sofa_dark_3
    gt: groundtruth.txt
  - name: sofa_shake
    path: sofa_shake
    gt: groundtruth.txt
  - name: table_3
    path: table_3
    gt: groundtruth.txt
  - name: table_4
    path: table_4
    gt: groundtruth.txt
  - name: table_7
    path: table_7
    gt: groundtruth.txt
  - name: vicon_light_1
    path: vicon_light_1
    gt: groundtruth.txt
  - name: vicon_light_2
    path: vicon_light_2
    gt: groundtruth.txt

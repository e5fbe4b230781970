# The paper's 7-Scenes panel (7 scenes, seq-01), every 2nd frame; add set: [data.colour_calib=FILE] for registered colour.
# Expected layout: datasets/ beside this repository (edit 'path' to your copy): 7-scenes/<sequence>.
name: 7scenes
defaults:
  model: pow3r
  dataset: 7-Scenes
  config: ../datasets/7scenes.yaml
sequences:
  - name: chess
    path: ../../../datasets/7-scenes/chess/seq-01
  - name: fire
    path: ../../../datasets/7-scenes/fire/seq-01
  - name: heads
    path: ../../../datasets/7-scenes/heads/seq-01
  - name: office
    path: ../../../datasets/7-scenes/office/seq-01
  - name: pumpkin
    path: ../../../datasets/7-scenes/pumpkin/seq-01
  - name: redkitchen
    path: ../../../datasets/7-scenes/redkitchen/seq-01
  - name: stairs
    path: ../../../datasets/7-scenes/stairs/seq-01

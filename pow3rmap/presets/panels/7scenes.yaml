# The paper's 7-Scenes panel (7 scenes, seq-01), every 2nd frame (datasets/7scenes.yaml); Chamfer
# against the paper's reference (GT depth of every 20th frame at its GT pose, culled at 4 m).
# Expected layout: <root>/<scene>/seq-01/frame-XXXXXX.{color.png,depth.png,pose.txt} as downloaded.
# Add set: [data.colour_calib=FILE] for registered colour. root is relative to this file; or --root DIR.
name: 7scenes
root: ../../../../datasets/7-scenes
defaults:
  model: pow3r
  dataset: 7-Scenes
  config: ../datasets/7scenes.yaml
  reference: gt-depth
sequences:
  - name: chess
    path: chess/seq-01
  - name: fire
    path: fire/seq-01
  - name: heads
    path: heads/seq-01
  - name: office
    path: office/seq-01
  - name: pumpkin
    path: pumpkin/seq-01
  - name: redkitchen
    path: redkitchen/seq-01
  - name: stairs
    path: stairs/seq-01

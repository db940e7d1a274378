# The shared SimpleSkin asset (Khronos sample, CC0) as a DQS source: 10 vertices, 2 joints.
run:
  name: simpleskin_dqs
source:
  kind: gltf
  path: ../tests/assets/SimpleSkin.gltf
  deformer: dqs
sampling:
  budget: 60
fit:
  max_helpers: 1

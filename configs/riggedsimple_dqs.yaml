# The shared RiggedSimple asset (a bending cylinder, (c) 2017 Cesium, CC BY 4.0) as a DQS source.
run:
  name: riggedsimple_dqs
source:
  kind: gltf
  path: ../tests/assets/RiggedSimple.glb
  deformer: dqs
sampling:
  budget: 120
fit:
  max_helpers: 2

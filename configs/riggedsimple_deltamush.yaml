# The shared RiggedSimple asset ((c) 2017 Cesium, CC BY 4.0) as a Delta Mush source.
run:
  name: riggedsimple_deltamush
source:
  kind: gltf
  path: ../tests/assets/RiggedSimple.glb
  deformer: delta_mush
sampling:
  budget: 120
fit:
  max_helpers: 2

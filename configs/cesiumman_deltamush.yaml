# The shared CesiumMan asset ((c) 2017 Cesium, CC BY 4.0; tests/assets/ATTRIBUTION.md): 3,273 vertices, 19 joints, as a Delta Mush source; H = 8, K = 4.
run:
  name: cesiumman_deltamush
source:
  kind: gltf
  path: ../tests/assets/CesiumMan.glb
  deformer: delta_mush
sampling:
  budget: 700
fit:
  max_helpers: 8
  max_influences: 4

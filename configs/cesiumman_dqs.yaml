# The shared CesiumMan asset ((c) 2017 Cesium, CC BY 4.0; tests/assets/ATTRIBUTION.md): 3,273 vertices, 19 joints, as a DQS source; H = 8, K = 4.
run:
  name: cesiumman_dqs
source:
  kind: gltf
  path: ../tests/assets/CesiumMan.glb
  deformer: dqs
sampling:
  budget: 700
fit:
  max_helpers: 8
  max_influences: 4

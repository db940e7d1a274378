# CesiumMan.glb (glTF sample "CesiumMan", (c) 2017 Cesium, CC BY 4.0; tests/assets/ATTRIBUTION.md): a real biped
# rigged in a DCC tool (19 joints, 3,273 vertices, one walk clip) as a DQS source: ~700 training poses, H = 8, K = 4.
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

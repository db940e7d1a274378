# CesiumMan.glb ((c) 2017 Cesium, CC BY 4.0; tests/assets/ATTRIBUTION.md) as a Delta Mush source: ~700 training
# poses, H = 8, K = 4.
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
  insertion_candidates: 6  # the best of 6 regions per insertion, as the other Delta Mush character configs
  insertion_score: heldback  # scored through the stand-in controller on held-back poses
  insertion_mirror: true  # and each region's left/right mirror image (docs/benchmarks.md, CesiumMan)

# CesiumMan ((c) 2017 Cesium, CC BY 4.0) imported by Blender's glTF importer, Armature with Preserve Volume +
# Corrective Smooth (10 iterations, Pin Boundaries: the mesh is split at its seams)
# (python scripts/build_blender_rigs.py --only cesiumman_pv_cs; the benchmark builds it when missing), evaluated by
# Blender; the range of motion from its walk clip.
run:
  name: blender_cesiumman_pv_cs
source:
  kind: blender
  path: ../runs/blender_rigs/cesiumman_pv_cs.blend
sampling:
  budget: 500
  rom: clips
fit:
  max_helpers: 6
  max_influences: 4

# The built-in quadruped character built in Blender (python scripts/build_blender_rigs.py --only quadruped_pv_cs): Armature with
# Preserve Volume + Corrective Smooth (10 iterations), evaluated by Blender itself; ~700 training poses, H = 8, K = 4.
run:
  name: blender_quadruped_pv_cs
source:
  kind: blender
  path: ../runs/blender_rigs/quadruped_pv_cs.blend
sampling:
  budget: 700
fit:
  max_helpers: 8
  max_influences: 4
  insertion_candidates: 6  # the smoothing spreads the error over the body, as Delta Mush does

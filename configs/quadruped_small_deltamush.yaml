# The built-in quadruped meshed coarser (1,728 vertices, 26 joints; torchrig/demo_characters.py) as a Delta Mush source:
# a game-sized mesh. ~700 training poses, H = 8, K = 4.
run:
  name: quadruped_small_deltamush
source:
  kind: demo
  demo: quadruped_small_deltamush
sampling:
  budget: 700
fit:
  max_helpers: 8
  max_influences: 4
  insertion_candidates: 6  # as the full-size quadruped's Delta Mush config

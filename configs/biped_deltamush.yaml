# The built-in biped character (torchrig/demo_characters.py) as a Delta Mush source: ~700 training poses, H = 8, K = 4.
run:
  name: biped_deltamush
source:
  kind: demo
  demo: biped_deltamush
sampling:
  budget: 700
fit:
  max_helpers: 8
  max_influences: 4
  insertion_candidates: 6  # the best of 6 regions per insertion: Delta Mush spreads its error over the body (docs/benchmarks.md)

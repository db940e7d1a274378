# The built-in quadruped character (torchrig/demo_characters.py) as a Delta Mush source: ~700 training poses, H = 8, K = 4.
run:
  name: quadruped_deltamush
source:
  kind: demo
  demo: quadruped_deltamush
sampling:
  budget: 700
fit:
  max_helpers: 8
  max_influences: 4
  insertion_candidates: 6  # the best of 6 regions per insertion: Delta Mush spreads its error over the body (docs/benchmarks.md)
  insertion_mirror: true  # and each region's left/right mirror image
  tol: 1.0e-3  # a helper count converges at 0.1 % per round, not 0.5 %: the helpers keep growing
  max_rounds_per_helper: 20
  region_error_ratio: 0.6  # smaller regions: rings added only while their error is 60 % of the seed's
# each measured against the earlier settings in docs/benchmarks.md, "What the Delta Mush character configs set"

# The built-in biped character (torchrig/demo_characters.py) as a DQS source: ~700 training poses, H = 8, K = 4.
run:
  name: biped_dqs
source:
  kind: demo
  demo: biped_dqs
sampling:
  budget: 700
fit:
  max_helpers: 8
  max_influences: 4
refine:
  iterations: 1500  # 3x the default: held-out and every clip better on both DQS characters (docs/benchmarks.md)

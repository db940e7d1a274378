# A roster for `torchrig batch configs/rosters/example.yaml` (format: torchrig/batch.py): the shared assets'
# configs, one with a variant, small enough for a laptop. Runs go to runs/example/<job>/, the summary to
# runs/example/index.html and runs/example/roster.json.
defaults:
  sampling.budget: 120
  run.progress: false
jobs:
  - config: ../riggedsimple_dqs.yaml
  - config: ../riggedsimple_dqs.yaml
    name: riggedsimple_dqs_h1
    overrides: {fit.max_helpers: 1}
  - config: ../simpleskin_dqs.yaml

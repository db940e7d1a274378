# Branched LBS skeleton demo (~600 vertices, 6 joints): LBS -> LBS, weights only.
run:
  name: branched
source:
  kind: demo
  demo: branched
sampling:
  budget: 240
fit:
  max_helpers: 0

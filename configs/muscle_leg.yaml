# Leg with ~11 virtual muscles (~500 vertices, ~20 joints).
run:
  name: muscle_leg
source:
  kind: demo
  demo: muscle_leg
sampling:
  budget: 400
fit:
  max_helpers: 6

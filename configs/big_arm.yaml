# Exaggerated arm with one big muscle (~16k vertices, 4 joints).
run:
  name: big_arm
source:
  kind: demo
  demo: big_arm
sampling:
  budget: 300
fit:
  max_helpers: 4

# Arm with five pose-space correctives (~600 vertices, 3 joints).
run:
  name: psd_arm
source:
  kind: demo
  demo: psd_arm
sampling:
  budget: 240
fit:
  max_helpers: 4

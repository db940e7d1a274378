# The bulging cylinder demo (~2k vertices, 3 joints, a rigid helper in the source): the README's demo.
run:
  name: cylinder
source:
  kind: demo
  demo: cylinder
sampling:
  budget: 240
fit:
  max_helpers: 4

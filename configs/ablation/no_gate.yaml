# Table 3 "without gate": both branches, summed instead of gated.
model:
  init_args:
    fusion: sum

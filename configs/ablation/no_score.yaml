# No quality-score head and no score loss; gated GAMs and the 1-layer Mamba block kept: Table 3 row 2
# ("Backbone, Gate, 1-layer").
model:
  init_args:
    use_score: false

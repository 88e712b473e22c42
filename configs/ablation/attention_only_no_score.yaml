# GAM layers without their Mamba2 branch and gate (graph attention alone), no quality score, the Mamba
# block (1 layer) kept: Table 3 row 1 ("Backbone, 1-layer"). HPNet plus one Mamba layer after the backbone.
model:
  init_args:
    fusion: attention
    use_score: false

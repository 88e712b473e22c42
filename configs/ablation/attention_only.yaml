# GAM layers without their Mamba2 branch and gate (graph attention alone), the Mamba block (1 layer) and
# the quality score kept: Table 3 row 3 ("Backbone, Score, 1-layer"), reading the "Gate" column as the
# GAM's Mamba branch with its gate. NOT HPNet: the network still holds Mamba2 layers (the Mamba block
# and the quality-score head); the HPNet baseline is configs/ablation/hpnet.yaml.
model:
  init_args:
    fusion: attention

# Five Mamba layers in the Mamba block after the backbone, gate and score kept: Table 3 row 6.
model:
  init_args:
    num_mamba_layers: 5

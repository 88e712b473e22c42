# Three Mamba layers in the Mamba block after the backbone, gate and score kept: Table 3 row 5.
model:
  init_args:
    num_mamba_layers: 3

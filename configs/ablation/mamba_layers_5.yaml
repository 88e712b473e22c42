# Table 3: five Mamba layers in the final Mamba block.
model:
  init_args:
    num_mamba_layers: 5

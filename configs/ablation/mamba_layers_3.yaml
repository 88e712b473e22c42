# Table 3: three Mamba layers in the final Mamba block.
model:
  init_args:
    num_mamba_layers: 3

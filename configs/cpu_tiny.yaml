# A tiny GAMDTP for CPU smoke runs, layered after a dataset config:
#   gamdtp fit --config configs/av2.yaml --config configs/cpu_tiny.yaml --data.root ...
trainer:
  accelerator: cpu
  devices: 1
  max_epochs: 2
  log_every_n_steps: 1
model:
  init_args:
    hidden_dim: 16
    num_heads: 2
    num_rep: 1
    warmup_epochs: 1  # the cosine schedule then follows trainer.max_epochs
    mamba_kwargs: {d_state: 8, head_dim: 8, expand: 2}
data:
  train_batch_size: 2
  val_batch_size: 2
  test_batch_size: 2
  num_workers: 0
  preprocess_workers: 1

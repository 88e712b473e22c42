# GAMDTP on Argoverse 1.1 motion forecasting (HPNet's Argoverse hyper-parameters).
# Shared values (hidden 128, 8 heads, K 6, N_rep 2, dropout 0.1, 1 Mamba layer, AdamW wd 1e-4,
# 4 warm-up epochs + cosine over trainer.max_epochs) are the GAMDTPModule defaults; `dataset`,
# `num_historical_steps` and `num_future_steps` are linked from `data` to `model`.
#   gamdtp fit --config configs/argoverse1.yaml --data.root /path/to/argoverse1
seed_everything: 1024
trainer:
  max_epochs: 64
  gradient_clip_val: null
  default_root_dir: runs/argoverse1
  callbacks:
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args: {logging_interval: epoch}
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint  # the best 3 by val_brier_minFDE
      init_args: {monitor: val_brier_minFDE, mode: min, save_top_k: 3}
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint  # last.ckpt: the latest state, at every validation
      init_args: {filename: last, enable_version_counter: false}
model:
  class_path: gamdtp.model.GAMDTPModule
  init_args:
    lane_radius: 50.0
    agent_radius: 50.0
    history_window: 20
    prediction_window: 20
    lr: 3.0e-4
data:
  root: data/argoverse1
  dataset: argoverse1
  train_split: train
  val_split: val
  test_split: test_obs
  num_historical_steps: 20
  num_future_steps: 30
  train_batch_size: 2
  val_batch_size: 4
  test_batch_size: 4
  num_workers: 4
  num_visible_steps: 2
  flip_p: 0.5
  agent_occlusion_ratio: 0.05
  lane_occlusion_ratio: 0.2

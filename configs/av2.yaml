# GAMDTP on Argoverse 2 motion forecasting (HPNet's hyper-parameters scaled to AV2's 5 s history).
#   gamdtp fit --config configs/av2.yaml --data.root /path/to/av2
seed_everything: 1024
trainer:
  max_epochs: 64
  default_root_dir: runs/av2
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
    history_window: 50
    prediction_window: 50
    lr: 3.0e-4
data:
  root: data/av2
  dataset: av2
  train_split: train
  val_split: val
  test_split: test
  num_historical_steps: 50
  num_future_steps: 60
  train_batch_size: 2
  val_batch_size: 4
  test_batch_size: 4
  num_workers: 4
  num_visible_steps: 2
  flip_p: 0.5
  agent_occlusion_ratio: 0.0
  lane_occlusion_ratio: 0.2

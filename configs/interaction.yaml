# GAMDTP on INTERACTION v1.2 multi-agent (HPNet's INTERACTION hyper-parameters: 80 m radii,
# lr 5e-4, 3 visible steps; joint winner-takes-all loss and joint metrics follow from the dataset).
#   gamdtp fit --config configs/interaction.yaml --data.root /path/to/interaction
seed_everything: 1024
trainer:
  max_epochs: 64
  default_root_dir: runs/interaction
  callbacks:
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args: {logging_interval: epoch}
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint  # the best 3 by val_minJointFDE
      init_args: {monitor: val_minJointFDE, mode: min, save_top_k: 3}
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint  # last.ckpt: the latest state, at every validation
      init_args: {filename: last, enable_version_counter: false}
model:
  class_path: gamdtp.model.GAMDTPModule
  init_args:
    lane_radius: 80.0
    agent_radius: 80.0
    history_window: 10
    prediction_window: 10
    lr: 5.0e-4
data:
  root: data/interaction
  dataset: interaction
  train_split: train
  val_split: val
  test_split: null
  predict_split: test_multi-agent
  num_historical_steps: 10
  num_future_steps: 30
  train_batch_size: 2
  val_batch_size: 4
  test_batch_size: 4
  num_workers: 4
  num_visible_steps: 3
  flip_p: 0.5
  agent_occlusion_ratio: 0.0
  lane_occlusion_ratio: 0.2

# GAMDTP trained on CPU on the raw EP0 intersection recording (INTERACTION
# recorded_trackfiles/DR_USA_Intersection_EP0), cut into 40-frame cases (10 observed + 30 future)
# every `window_stride` frames and split in time: no training window shares a frame with a
# validation window (see datamodules.readers.interaction_recordings.split_windows_in_time).
#   gamdtp fit --config configs/interaction_ep0_cpu.yaml --data.root /path/to/interaction
#   gamdtp predict --config configs/interaction_ep0_cpu.yaml --data.root ... --ckpt_path <ckpt>
# (predict writes the INTERACTION submission for root/test_multi-agent/*_obs.csv)
# The recipe (README "Learning on a real intersection"): training windows every 2 frames (761),
# validation windows every 10 (37); one residual per GAM layer; a learned anchor per mode (without
# it the 6 modes collapse to one trajectory on this small set); the warm-up + cosine schedule per
# step over the ~12.5 epochs that fit in 30 minutes with OMP_NUM_THREADS=1; against the train/val
# gap of 42 training vehicles: AdamW weight decay 0.05, 10 % of the agent steps and 20 % of the
# lanes occluded in training.
seed_everything: 0
trainer:
  accelerator: cpu
  devices: 1
  max_epochs: 1000
  max_time: "00:00:30:00"
  val_check_interval: 0.5
  log_every_n_steps: 10
  default_root_dir: runs/interaction_ep0_cpu
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint  # the best by val_minJointFDE
      init_args: {monitor: val_minJointFDE, mode: min, save_top_k: 1}
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint  # last.ckpt: the latest state, at every validation
      init_args: {filename: last, enable_version_counter: false}
model:
  class_path: gamdtp.model.GAMDTPModule
  init_args:
    hidden_dim: 64
    num_heads: 4
    num_rep: 1
    dropout: 0.1
    lane_radius: 30.0
    agent_radius: 30.0
    history_window: 10
    prediction_window: 10
    gam_residual: single
    mode_anchor_std: 2.0
    # the measured best of the accuracy comparison (README "GAMDTP against HPNet, measured"; the
    # benchmarks/plans runs pin their own values): both Mamba orders reversed (the focal agent and
    # mode 0 read all other agents / modes) and the losses on the scored cars only (HPNet's rule)
    agent_order: reverse
    mode_order: reverse
    loss_agents: scored
    lr: 1.0e-3
    weight_decay: 0.05
    schedule_interval: step
    warmup_epochs: 0.3
    max_epochs: 12.5
    mamba_kwargs: {d_state: 16, head_dim: 16, expand: 2}
data:
  root: data/interaction
  dataset: interaction
  train_split: recorded_trackfiles
  val_split: recorded_trackfiles
  test_split: null
  predict_split: test_multi-agent
  num_historical_steps: 10
  num_future_steps: 30
  train_batch_size: 4
  val_batch_size: 8
  num_workers: 0
  num_visible_steps: 3
  flip_p: 0.5
  agent_occlusion_ratio: 0.1
  lane_occlusion_ratio: 0.2
  source_options: {window_stride: 10}
  split_options:
    train: {windows: train, window_stride: 2}
    val: {windows: val}

# GAMDTP trained on CPU on two real INTERACTION intersections at once, 30 CPU-minutes, one thread:
#   * DR_USA_Intersection_EP0: the raw recording (recorded_trackfiles) split in time, training windows
#     every 2 frames from frames 1-1560, validation windows every 10 frames from 1601-2000 (as in
#     configs/interaction_ep0_cpu.yaml);
#   * DR_USA_Intersection_GL: v1.2 multi-agent cases of train/DR_USA_Intersection_GL_train.csv, cases
#     1-32 for training and 33-40 (never trained on) for validation.
# Validation logs each part (val_ep0_*, val_gl_*) and both together (val_*); the checkpoint keeps the
# best val_minJointFDE over both. The budget is CPU time (gamdtp.budget.CPUTimeBudget, 30 minutes of
# one thread: the same compute on a busy machine as on a quiet one), and the warm-up + cosine schedule
# is spread over it (schedule_interval: time; the warm-up is warmup_epochs / max_epochs of the budget).
#   OMP_NUM_THREADS=1 gamdtp fit --config configs/interaction_two_sites_cpu.yaml --data.root /path/to/interaction
# The rest of the recipe is the EP0 recipe's (see that file).
seed_everything: 0
trainer:
  accelerator: cpu
  devices: 1
  max_epochs: 1000
  val_check_interval: 0.5
  log_every_n_steps: 10
  default_root_dir: runs/interaction_two_sites_cpu
  callbacks:
    - class_path: gamdtp.budget.CPUTimeBudget
      init_args: {duration: "00:00:30:00"}
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint  # the best by val_minJointFDE (both parts)
      init_args: {monitor: val_minJointFDE, mode: min, save_top_k: 1}
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint  # last.ckpt: the latest state, at every validation
      init_args: {filename: last, enable_version_counter: false}
model:
  class_path: gamdtp.model.GAMDTPModule
  init_args:
    hidden_dim: 64
    num_heads: 4
    num_rep: 1
    # no dropout and no occlusion augmentation (below): at this budget (~2600 steps) they cost more than
    # they give. Three seeds at 8d3b3db: EP0 minJointFDE 1.013 +- 0.042, GL 33-40 1.488 +- 0.072 without
    # them, 1.208 +- 0.012 / 1.673 +- 0.124 with dropout 0.1 and occlusion 0.1 / 0.2 (docs/results.md,
    # "Regularisation on the two-site recipe"; benchmarks/plans/two_sites_screen.yaml)
    dropout: 0.0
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
    schedule_interval: time
    warmup_epochs: 0.3
    max_epochs: 12.5
    mamba_kwargs: {d_state: 16, head_dim: 16, expand: 2}
data:
  root: data/interaction
  dataset: interaction
  train_split: null
  val_split: null
  test_split: null
  predict_split: test_multi-agent
  num_historical_steps: 10
  num_future_steps: 30
  train_batch_size: 4
  val_batch_size: 8
  num_workers: 0
  num_visible_steps: 3
  flip_p: 0.5
  agent_occlusion_ratio: 0.0
  lane_occlusion_ratio: 0.0
  source_options: {window_stride: 10}
  parts:
    train:
      - {name: ep0, split: recorded_trackfiles, options: {windows: train, window_stride: 2}}
      - {name: gl, split: train, options: {files: [DR_USA_Intersection_GL_train], case_range: [1, 32]}}
    val:
      - {name: ep0, split: recorded_trackfiles, options: {windows: val}}
      - {name: gl, split: train, options: {files: [DR_USA_Intersection_GL_train], case_range: [33, 40]}}

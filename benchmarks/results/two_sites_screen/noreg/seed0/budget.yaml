model:
  init_args:
    schedule_interval: time
trainer:
  callbacks:
  - class_path: gamdtp.budget.CPUTimeBudget
    init_args:
      duration: 00:00:30:00
  - class_path: lightning.pytorch.callbacks.ModelCheckpoint
    init_args:
      mode: min
      monitor: val_minJointFDE
      save_top_k: 1
  - class_path: lightning.pytorch.callbacks.ModelCheckpoint
    init_args:
      enable_version_counter: false
      filename: last
  - class_path: lightning.pytorch.callbacks.ModelCheckpoint
    init_args:
      filename: latest/{step}
      mode: max
      monitor: step
      save_top_k: 5
  default_root_dir: /work/runs/two_sites_screen/noreg/seed0
  enable_progress_bar: false
  logger:
    class_path: lightning.pytorch.loggers.CSVLogger
    init_args:
      name: csv
      save_dir: /work/runs/two_sites_screen/noreg/seed0
  max_time: null

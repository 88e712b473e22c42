# SLURM requeue on preemption or time limit, layered after a dataset config (Lightning's own mechanism):
#   #SBATCH --signal=SIGUSR1@90        # SLURM sends SIGUSR1 90 s before the end of the job
#   #SBATCH --requeue
#   srun gamdtp fit --config configs/av2.yaml --config configs/slurm_requeue.yaml --ckpt_path last
# On SIGUSR1 Lightning saves <trainer.default_root_dir>/hpc_ckpt_<n>.ckpt and runs `scontrol requeue <job id>`;
# SLURM then ends the job with SIGTERM, on which `gamdtp fit` finishes the running batch, writes last.ckpt and exits
# with status 143. The requeued job runs the same command: `--ckpt_path last` resumes the newer of the two
# checkpoints (on the first start, with no checkpoint yet, it starts from scratch).
trainer:
  plugins:
    - class_path: lightning.fabric.plugins.environments.SLURMEnvironment
      init_args:
        auto_requeue: true
        requeue_signal: SIGUSR1

# GAMDTP against HPNet on the two-site recipe (configs/interaction_two_sites_cpu.yaml: EP0 + GL cases
# 1-32 for training; EP0 validation windows and GL cases 33-40, never trained on, for validation):
#   python benchmarks/compare.py benchmarks/plans/two_sites.yaml --root $D --cache-dir <tmp> \
#       --out runs/compare/two_sites --parts "" ep0_ gl_
recipe: configs/interaction_two_sites_cpu.yaml
cpu_time: "00:00:30:00"
seeds: [0, 1, 2]
monitor: val_minJointFDE
# the recipes now default to agent_order / mode_order reverse and loss_agents scored (the measured
# best); every variant pins what its kept runs were trained with
variants:
  hpnet: {configs: [configs/ablation/hpnet.yaml], args: [--model.init_args.loss_agents, all]}
  # HPNet's own supervision rule (the cars the benchmark scores), the same rule as gamdtp_best
  hpnet_scored: {configs: [configs/ablation/hpnet.yaml], args: [--model.init_args.loss_agents, scored]}
  gamdtp: {args: [--model.init_args.agent_order, forward, --model.init_args.mode_order, forward, --model.init_args.loss_agents, all]}
  # the EP0 screening's closest options together (benchmarks/plans/ep0_screen.yaml): both orders reversed, cars only in the loss
  gamdtp_best: {args: [--model.init_args.agent_order, reverse, --model.init_args.mode_order, reverse, --model.init_args.loss_agents, scored]}

# Screening of the Mamba orders and of the supervised agents on the EP0 recipe: two seeds, a shorter
# budget (8 CPU-minutes); the options that win here go on to the final three-seed rows.
#   python benchmarks/compare.py benchmarks/plans/ep0_screen.yaml --root $D --cache-dir <cache> \
#       --out runs/compare/ep0_screen
# These runs were not kept; docs/results.md shows the table recorded with them.
recipe: configs/interaction_ep0_cpu.yaml
cpu_time: "00:00:08:00"
seeds: [0, 1]
monitor: val_minJointFDE
# the recipes now default to agent_order / mode_order reverse and loss_agents scored (the measured
# best); every variant pins what its kept runs were trained with
variants:
  hpnet: {configs: [configs/ablation/hpnet.yaml], args: [--model.init_args.loss_agents, all]}
  gamdtp: {args: [--model.init_args.agent_order, forward, --model.init_args.mode_order, forward, --model.init_args.loss_agents, all]}
  reverse: {args: [--model.init_args.agent_order, reverse, --model.init_args.mode_order, reverse, --model.init_args.loss_agents, all]}
  bidirectional: {args: [--model.init_args.agent_order, bidirectional, --model.init_args.mode_order, bidirectional, --model.init_args.loss_agents, all]}
  neighbourhood: {args: [--model.init_args.agent_order, neighbourhood, --model.init_args.mode_order, neighbourhood, --model.init_args.loss_agents, all]}
  scored: {args: [--model.init_args.agent_order, forward, --model.init_args.mode_order, forward, --model.init_args.loss_agents, scored]}
  expand1: {args: [--model.init_args.agent_order, forward, --model.init_args.mode_order, forward, --model.init_args.loss_agents, all, --model.init_args.mamba_kwargs, "{d_state: 16, head_dim: 16, expand: 1}"]}

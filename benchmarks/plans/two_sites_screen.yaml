# Screening for the two-site recipe's GL gap (issue 29): one seed each at the recipe's budget, against the three
# seeds of concat in benchmarks/results/two_sites_mixing. A variant that looks better on GL 33-40 without losing EP0
# is then trained with seeds 0-2 at one commit, beside concat rerun at the same commit (docs/results.md,
# "Regularisation on the two-site recipe"); noreg was, and became the recipe's default:
#   python benchmarks/compare.py benchmarks/plans/two_sites_screen.yaml --root $D --cache-dir <tmp> \
#       --out runs/compare/two_sites_screen --parts "" ep0_ gl_ --parallel 3 --only noreg --seeds 0 1 2 --derived
# Every variant pins its regularisation (the recipe's default changed after these runs).
recipe: configs/interaction_two_sites_cpu.yaml
cpu_time: "00:00:30:00"
seeds: [0]
monitor: val_minJointFDE
keep_last: 5
variants:
  # no regularisation (no attention dropout, no agent or lane occlusion): the 30-minute budget trains ~2000-2900 steps
  noreg: {args: [--model.init_args.agent_order, reverse, --model.init_args.mode_order, reverse, --model.init_args.loss_agents, scored, --model.init_args.dropout, "0.0", --data.agent_occlusion_ratio, "0.0", --data.lane_occlusion_ratio, "0.0"]}
  # twice the peak learning rate
  lr2x: {args: [--model.init_args.agent_order, reverse, --model.init_args.mode_order, reverse, --model.init_args.loss_agents, scored, --model.init_args.lr, "2.0e-3", --model.init_args.dropout, "0.1", --data.agent_occlusion_ratio, "0.1", --data.lane_occlusion_ratio, "0.2"]}

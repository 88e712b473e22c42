# Mixing weights of the two-site recipe's training parts (issue 29): configs/interaction_two_sites_cpu.yaml trains on
# EP0 recording windows (761) and GL cases 1-32 (32); without data.part_weights the parts are concatenated, so GL is
# 4 % of an epoch. Every variant keeps the recipe's defaults when they ran (agent_order / mode_order reverse,
# loss_agents scored, dropout 0.1, agent / lane occlusion 0.1 / 0.2: pinned here, the recipe has no regularisation
# since) and the epoch length (793 samples); it changes only how the epoch is drawn from the parts.
#   python benchmarks/compare.py benchmarks/plans/two_sites_mixing.yaml --root $D --cache-dir <tmp> \
#       --out runs/compare/two_sites_mixing --parts "" ep0_ gl_
recipe: configs/interaction_two_sites_cpu.yaml
cpu_time: "00:00:30:00"
seeds: [0, 1, 2]
monitor: val_minJointFDE
# the checkpoints of the last 5 validations of each run are kept for averaging (added after seed 0 of balanced and
# gl_half ran: those two runs have none; the callback only saves files, it does not change the training)
keep_last: 5
variants:
  # GL at the same share as EP0 (each GL case 12-13 times an epoch)
  balanced: {args: [--model.init_args.agent_order, reverse, --model.init_args.mode_order, reverse, --model.init_args.loss_agents, scored, --data.part_weights, balanced, --model.init_args.dropout, "0.1", --data.agent_occlusion_ratio, "0.1", --data.lane_occlusion_ratio, "0.2"]}
  # GL at half the share of EP0 (each GL case 8-9 times an epoch)
  gl_half: {args: [--model.init_args.agent_order, reverse, --model.init_args.mode_order, reverse, --model.init_args.loss_agents, scored, --data.part_weights, "{ep0: 2, gl: 1}", --model.init_args.dropout, "0.1", --data.agent_occlusion_ratio, "0.1", --data.lane_occlusion_ratio, "0.2"]}
  # today's default: the parts concatenated (the same settings as two_sites.yaml's gamdtp_best)
  concat: {args: [--model.init_args.agent_order, reverse, --model.init_args.mode_order, reverse, --model.init_args.loss_agents, scored, --model.init_args.dropout, "0.1", --data.agent_occlusion_ratio, "0.1", --data.lane_occlusion_ratio, "0.2"]}

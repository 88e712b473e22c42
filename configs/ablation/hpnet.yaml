# The HPNet baseline (Tang et al., CVPR 2024), the backbone GAMDTP builds on: attention in every module
# (each GAM layer is its graph attention alone: no Mamba2 branch, no gate), no Mamba block after the
# backbone, no quality score. The network this builds holds no Mamba2 layer (tests/test_shipped_configs.py).
# Not a row of the paper's Table 3 (every row there keeps a Mamba block of 1, 3 or 5 layers).
# Recipe-level settings of the config it is layered on (mode anchors, occlusion, schedule) stay, so a
# comparison row differs from GAMDTP in the architecture alone.
#   --config configs/interaction_ep0_cpu.yaml --config configs/ablation/hpnet.yaml
model:
  init_args:
    fusion: attention
    num_mamba_layers: 0
    use_score: false

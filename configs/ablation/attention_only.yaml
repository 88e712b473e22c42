# Table 3 row 1 / the HPNet backbone: GAT only in every GAM (no Mamba branch, no gate).
# Layer after a dataset config: --config configs/interaction.yaml --config configs/ablation/attention_only.yaml
model:
  init_args:
    fusion: attention

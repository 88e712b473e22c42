# Both GAM branches kept but summed instead of gated (P + A + M): another reading of Table 3's rows
# without "Gate" (rows 1 and 3 read it as attention alone: attention_only*.yaml). Score and Mamba block kept.
model:
  init_args:
    fusion: sum

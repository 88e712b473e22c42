# Table 3 "without score": no quality-score head and no score loss.
model:
  init_args:
    use_score: false

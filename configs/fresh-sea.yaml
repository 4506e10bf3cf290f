# A fresh sea: the embedded surrogate with other random wave phases (seed 1), runs no model
# or study here was tuned on. Score a model on it without retraining:
#   hpo-nowcast score --study gru-tpe-quick-wide --config configs/fresh-sea.yaml
# (the same runs as CSV records: hpo-nowcast data generate --out DIR --seed 1)
data:
  source: embedded
  surrogate_seed: 1

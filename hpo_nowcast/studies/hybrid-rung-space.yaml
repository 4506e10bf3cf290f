# The main job's space with a final rung (issue 43): the search as in hybrid-space.yaml, at
# the quick budget and unpruned (its trials' ranks are what the fidelity measurement measured,
# benchmarks/results/fidelity/, and a pruned trial could not enter the rung), then the best
# `final_rung` configurations trained again at refit's budget; the study's best trial is the
# best of those, and refit takes it as its seed 0 (docs/studies.md).
sampler: tpe
n_startup_trials: 8
space:
  num_layers: {low: 1, high: 2}
  hidden_units: {low: 20, high: 200, log: true}
  dropout: {low: 0.1, high: 0.5}
  learning_rate: {low: 1.0e-4, high: 1.0e-2, log: true}
  skip: {choices: [linear]}
pruner: none
keep_best: 3
final_rung: 3

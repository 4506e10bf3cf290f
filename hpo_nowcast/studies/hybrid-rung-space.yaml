# The main job (the default of tpe, gp and random; issue 43): hybrid-space.yaml's search, at
# the quick budget with the median pruner, then its final rung: the best `final_rung`
# configurations trained again at refit's budget. The study's best trial is the best of
# those, its value that model's validation loss, and refit takes it as its seed 0
# (docs/studies.md, "A final rung"). Its own study names end in -hybrid-rung, so a study
# started under hybrid-space.yaml keeps its meaning when resumed.
sampler: tpe
n_startup_trials: 8
space:
  num_layers: {low: 1, high: 2}
  hidden_units: {low: 20, high: 200, log: true}
  dropout: {low: 0.1, high: 0.5}
  learning_rate: {low: 1.0e-4, high: 1.0e-2, log: true}
  skip: {choices: [linear]}
pruner: median
keep_best: 3
final_rung: 3

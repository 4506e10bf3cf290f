# Bayesian optimization over the paper's three dimensions, as ranges over the grid's span.
sampler: tpe
n_startup_trials: 8
space:
  num_layers: {low: 1, high: 2}
  hidden_units: {low: 20, high: 200, log: true}
  dropout: {low: 0.1, high: 0.5}
pruner: median
keep_best: 3

# The widened space: deeper, wider, learning rate, and the hybrid linear skip.
# Dropout never reaches 0: the Monte Carlo band needs it.
sampler: tpe
n_startup_trials: 8
space:
  num_layers: {low: 1, high: 3}
  hidden_units: {low: 16, high: 256, log: true}
  dropout: {low: 0.05, high: 0.5}
  learning_rate: {low: 1.0e-4, high: 1.0e-2, log: true}
  skip: {choices: [none, linear]}
pruner: median
keep_best: 3

# The main job's space: the paper's three hyperparameters and the learning rate, over the
# hybrid, which starts as the tuned linear map (its linear part frozen) and learns the residual,
# with the per-variable guard fitted on validation after training (docs/model.md). Dropout
# never reaches 0: the Monte Carlo band needs it.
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

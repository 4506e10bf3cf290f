# The paper's grid search, exactly: layers {1, 2} x hidden units {20, 50, 100, 200} x dropout
# {0.1, 0.2, 0.5} = 24 trials of the paper's model (no linear skip), no pruning.
sampler: grid
space:
  num_layers: {choices: [1, 2]}
  hidden_units: {choices: [20, 50, 100, 200]}
  dropout: {choices: [0.1, 0.2, 0.5]}
pruner: none
keep_best: 3

# The paper's grid on the main job's model: layers {1, 2} x hidden units {20, 50, 100, 200} x
# dropout {0.1, 0.2, 0.5} = 24 trials of the guarded hybrid (linear part frozen), the learning
# rate at its default; the grid that the samplers of hybrid-space race (compare), no pruning.
sampler: grid
space:
  num_layers: {choices: [1, 2]}
  hidden_units: {choices: [20, 50, 100, 200]}
  dropout: {choices: [0.1, 0.2, 0.5]}
  skip: {choices: [linear]}
pruner: none
keep_best: 3

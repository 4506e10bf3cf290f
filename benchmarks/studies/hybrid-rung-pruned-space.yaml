# hybrid-rung-space with the median pruner in the search (issue 43: the pruner measured, not
# assumed): benchmarks/final_rung_main_job.sh runs it as hybrid-rung-space is run.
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

# Accuracy against on-board latency: the widened space, two objectives, both minimized: the
# validation loss and the latency of one 200-realization nowcast on one thread (this machine's
# cost model, hpo_nowcast/onboard/latency.py). No pruning by the loss; --max-latency-ms prunes a trial
# over the limit before it trains. Every checkpoint on the Pareto front is kept.
sampler: tpe
n_startup_trials: 8
objectives: [val_loss, latency]
space:
  num_layers: {low: 1, high: 3}
  hidden_units: {low: 16, high: 256, log: true}
  dropout: {low: 0.05, high: 0.5}
  learning_rate: {low: 1.0e-4, high: 1.0e-2, log: true}
  skip: {choices: [none, linear]}
pruner: none
keep_best: 3

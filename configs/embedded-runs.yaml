# The default windows (25 -> 30 steps at 8.6 Hz: 2.9 s observed, 3.5 s predicted) on the
# split of configs/embedded-20s.yaml (whole runs 6/1/1), so the two horizons compare.
data:
  source: embedded
  split:
    mode: runs
    train_runs: [1, 2, 3, 4, 5, 6]
    validation_runs: [7]
    test_runs: [8]

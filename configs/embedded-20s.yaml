# The paper's stated horizon: "about 18 s of observation ... approximately 20 s of ahead
# prediction" with 25 and 30 steps. At the paper's 8.6 Hz those steps are only 2.9 s and
# 3.5 s (see the README, "Windows, scaling and splits"), so this config keeps the steps and
# takes one step every 0.70 s: 129.2 Hz / 90 = 1.436 Hz, 17.4 s observed, 20.9 s predicted.
data:
  source: embedded
  rate_hz: 1.435555556
  encoder_steps: 25
  decoder_steps: 30
  # A run is 415 s, 596 samples at this rate: the chronological 6 % test part (36 samples)
  # holds no 55-step window. So whole runs: 6 train, 1 validates, 1 tests. The 3.5 s horizon
  # is also reported on this split (configs/embedded-runs.yaml), so the two compare.
  split:
    mode: runs
    train_runs: [1, 2, 3, 4, 5, 6]
    validation_runs: [7]
    test_runs: [8]

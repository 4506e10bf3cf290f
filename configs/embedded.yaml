# The default run: the embedded sea-state-7 surrogate of the paper's CFD data set and the
# paper's best model. Every key is shown with its default; `hpo-nowcast train` without
# --config uses exactly these values.
data:
  source: embedded          # embedded | records (your own files, see hakusan.yaml)
  surrogate_seed: 5415      # random wave phases of the 8 runs
  # variables / inputs / targets: default all ten
  #   wave, surge, sway, heave, roll, pitch, yaw, rudder, ip3, ip5
  rate_hz: 8.613333333333333  # 129.2 Hz / 15, as in the paper (the float of 129.2 / 15)
  encoder_steps: 25         # the paper's T (2.9 s at 8.6 Hz); or encoder_seconds
  decoder_steps: 30         # the paper's T' - T (3.5 s at 8.6 Hz); or decoder_seconds
  train_stride: 1           # step between training windows
  validation_stride: 1      # step between validation windows (test windows: every one)
  split:
    mode: chronological     # first 70 % of every run trains, next 24 % validates, last 6 % tests
    fractions: [0.70, 0.24, 0.06]
    # mode: runs            # or whole runs, by name or 1-based index:
    # train_runs: [1, 2, 3, 4, 5, 6]
    # validation_runs: [7]
    # test_runs: [8]
  lower_bounds: {}          # target: value its forecasts, samples and band never go below
                            # (unit of the target; baselines too): {ip3: 0.0, ip5: 0.0}
                            # holds the probes at their dry level (docs/model.md)
model:
  cell: gru                 # rnn | gru | lstm
  num_layers: 1
  hidden_units: 100         # the paper's M
  dropout: 0.2              # time-locked MC-dropout masks on hidden layer inputs and outputs
  observation_dropout: false  # also mask the observed variables (drops a whole history)
  recurrent_dropout: false  # also mask the recurrent state (slower)
  skip: none                # linear: the hybrid, a linear map of the window plus the network
  skip_ridge: auto          # the hybrid's linear map: ridge chosen on validation, or a number
  skip_training: frozen     # frozen | joint: train the linear map with the network too
training:
  batch_size: 512
  learning_rate: 0.001
  max_epochs: 1000
  patience: 20              # early stopping on the validation loss
  seed: 0
  threads: null             # torch threads; null keeps torch's default
  input_noise: false        # data.sensor_noise on the training inputs (measured worse: docs/model.md)
  censored_loss: false      # train on the output held at data.lower_bounds (with bounds: better)
baselines:
  linear_ridge: auto        # the linear map every result is shown next to: its ridge chosen
                            # on validation per target over 0 and 1e-16 .. 1e-1, or a number

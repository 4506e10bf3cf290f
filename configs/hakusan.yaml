# A real ship at sea: the HAKUSAN record (1 Hz, 1000 samples, no time column; see
# ../shared/data/README.md). Four variables; the model runs at the record's rate, since
# records are never up-sampled. Windows in seconds: 20 s observed, 10 s predicted, which
# leaves 31 test windows in the last 6 % (60 s) of the record.
data:
  source: records
  records:
    files: [../../shared/data/hakusan.csv]   # relative to this file
    time_column: null
    sample_rate_hz: 1.0
    columns: {YawRate: yaw_rate, Rolling: roll, Pitching: pitch, Rudder: rudder}
  rate_hz: 1.0
  encoder_seconds: 20
  decoder_seconds: 10
model:
  cell: gru
  hidden_units: 50
  dropout: 0.2
training:
  batch_size: 128
  max_epochs: 300
  patience: 30

# The paper's condition as a ship's sensors record it, per sample at 129.2 Hz (the model's
# 8.6 Hz averages the white part down by about 4): a wave radar, GNSS position (a slow drift
# of its own), a motion reference unit's heave, roll and pitch, a gyrocompass, the rudder
# angle transmitter and two capacitance immersion probes. White noise plus an
# Ornstein-Uhlenbeck drift of the given standard deviation and correlation time.
description: the paper's condition with realistic sensor noise on every channel
hs_m: 7.0
tp_s: 9.2
gamma: 3.3
heading_deg: 300
froude: 0.33
spreading: none
n_components: 200
noise:
  wave: {white: 0.10}
  surge: {white: 0.30, drift: 0.50, drift_time_s: 300}
  sway: {white: 0.30, drift: 0.50, drift_time_s: 300}
  heave: {white: 0.05, drift: 0.05, drift_time_s: 60}
  roll: {white: 0.10, drift: 0.02, drift_time_s: 120}
  pitch: {white: 0.10, drift: 0.02, drift_time_s: 120}
  yaw: {white: 0.20, drift: 0.10, drift_time_s: 300}
  rudder: {white: 0.20}
  ip3: {white: 0.02}
  ip5: {white: 0.02}

# The embedded surrogate with its immersion probes held at their dry level: the model's
# forecasts, samples and band (and the baselines in every table) never go below 0 m for
# ip3 and ip5 (docs/model.md, "Bounded targets"). Every other key at its default
# (configs/embedded.yaml shows them all).
data:
  lower_bounds: {ip3: 0.0, ip5: 0.0}

# The embedded surrogate with its immersion probes held at their dry level: the model's
# forecasts, samples and band (and the baselines in every table) never go below 0 m for
# ip3 and ip5, and the network trains on its output as it is served, held at the bound (the
# censored loss: on validation and a fresh sea about a tenth below the plain MSE's mean NRMSE;
# docs/model.md, "Bounded targets"). Every other key at its default (configs/embedded.yaml
# shows them all).
data:
  lower_bounds: {ip3: 0.0, ip5: 0.0}
training:
  censored_loss: true

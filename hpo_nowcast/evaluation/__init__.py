"""Evaluation: Monte Carlo dropout forecasts, the band, reports and figures, scoring.

Imports the base layer, :mod:`hpo_nowcast.data` and :mod:`hpo_nowcast.models`. ``band`` is
numpy only, so that the on-board nowcaster uses it without torch.
"""

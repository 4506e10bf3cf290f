"""Models: the one Seq2Seq, its training, paused trainings, the baselines, checkpoints.

Imports the base layer and :mod:`hpo_nowcast.data`, nothing above.
"""

"""Models: the one Seq2Seq, its training, paused trainings, the baselines, checkpoints, and
the safety (robust map, novelty switch, persistence hand-off) a hybrid carries off its sea.

Imports the base layer and :mod:`hpo_nowcast.data`, nothing above.
"""

"""Data: the surrogate sea, users' records, the causal resampler, scaling, windows and splits.

The first stage; it imports only the base layer (``errors``, ``config``, ``paths``,
``metrics``, ``tables``). Its modules load on import, not here.
"""

"""Visual noises of GOI-NAV (paper A.1.4): one module each with its task card, behind
:class:`~goinav_sim.noises.base.Noise`. Each registers itself by name in :mod:`goinav_sim.registry`,
which discovers every module of this package: a new noise is one file.

:mod:`goinav_sim.corruptions` samples a rollout's parameters and applies them to frames.
"""

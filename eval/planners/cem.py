"""``cem``: the Cross-Entropy Method of paper 3.6 and A.2.6 (:mod:`eval.cem`), receding horizon.

Presets ``paper`` (A.2.6 exactly), ``cpu`` (the default: two shared cores) and ``tiny`` (smoke
tests); ``naive=True`` plans with the reference implementation (``solve_naive``).
"""

from eval.cem import PRESETS, RecedingHorizonCEM
from eval.planners import register_planner

register_planner("cem", presets=PRESETS, default_preset="cpu")(RecedingHorizonCEM)

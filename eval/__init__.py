"""Closed-loop evaluation and scoring (paper 3.6, A.1.7, A.2.6, A.2.7). `eval.score` needs only numpy, pyarrow, polars.

Names resolve lazily (PEP 562), so importing the package, or the `goinav` CLI, does not pull in
sapien or torch until something that needs them is used.
"""

import importlib

_EXPORTS = {
    "score_directory": "eval.score",
    "read_suite": "eval.score",
    "score_rollouts": "eval.score",
    "contract_json": "eval.score",
    "GeodesicOracle": "eval.geodesic",
    "evaluate": "eval.closed_loop",
    "evaluate_model": "eval.closed_loop",
    "load_suite": "eval.closed_loop",
    "PlannerPolicy": "eval.policies",
    "Planner": "eval.planners",
    "register_planner": "eval.planners",
    "make_planner": "eval.planners",
    "planner_names": "eval.planners",
    "ROLLOUT_COLUMNS": "eval.rollouts",
    "CEMConfig": "eval.cem",
    "RecedingHorizonCEM": "eval.cem",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

"""GOI-NAV in SAPIEN (paper 4, A.1): scenes, conditions, prior, corruptions, oracle, policies, GoinavEnv.

Names resolve lazily (PEP 562), so importing the package, or the `goinav` CLI, does not pull in
sapien or torch until something that needs them is used.
"""

import importlib

_EXPORTS = {
    "GoinavEnv": "goinav_sim.env",
    "ENV_ID": "goinav_sim.env",
    "RenderConfig": "goinav_sim.scene",
    "CameraModel": "goinav_sim.camera",
    "make_family_sheets": "goinav_sim.sheet",
    "Condition": "goinav_sim.condition",
    "aligned_conditions": "goinav_sim.condition",
    "inconsistent_conditions": "goinav_sim.condition",
    "all_conditions": "goinav_sim.condition",
    "Layout": "goinav_sim.layout",
    "sample_layout": "goinav_sim.layout",
    "make_job": "goinav_sim.jobs",
    "default_job": "goinav_sim.jobs",
    "validate_job": "goinav_sim.jobs",
    "job_condition": "goinav_sim.jobs",
    "build_prior": "goinav_sim.prior",
    "PriorQuery": "goinav_sim.prior",
    "CorruptionParams": "goinav_sim.corruptions",
    "sample_corruption": "goinav_sim.corruptions",
    "apply_corruption": "goinav_sim.corruptions",
    "apply_corruption_batch": "goinav_sim.corruptions",
    "OccupancyGrid": "goinav_sim.oracle",
    "astar": "goinav_sim.oracle",
    "plan_route": "goinav_sim.oracle",
    "POLICIES": "goinav_sim.policies",
    "make_policy": "goinav_sim.policies",
    "make_sheet": "goinav_sim.sheet",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

"""GeoMamba-WM (paper 3, A.2): encoders, SSM corrector, fusion, predictor, aux head, baselines, trainer.

Names resolve lazily (PEP 562), so importing the package, or the `goinav` CLI, does not pull in
sapien or torch until something that needs them is used.
"""

import importlib

_EXPORTS = {
    "GeometryCorrector": "geomamba.corrector",
    "GeoMambaWM": "geomamba.model",
    "teacher_loss": "geomamba.model",
    "DinoWM": "geomamba.baselines",
    "WorldModel": "geomamba.world_model",
    "register_model": "geomamba.world_model",
    "get_model_class": "geomamba.world_model",
    "available_models": "geomamba.world_model",
    "build_model": "geomamba.world_model",
    "GeoMambaConfig": "geomamba.config",
    "preset": "geomamba.config",
    "PRESETS": "geomamba.config",
    "ABLATIONS": "geomamba.config",
    "apply_overrides": "geomamba.config",
    "load_vision_encoder": "geomamba.vit",
    "frozen_dinov2": "geomamba.vit",
    "encoder_info": "geomamba.weights",
    "train": "geomamba.train",
    "load_model": "geomamba.train",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

"""GOI-NAV datasets (paper A.1.5, A.1.6, A.2.4): recipes, generation, MCAP episodes, indexes, loaders, feature cache.

Names resolve lazily (PEP 562), so importing the package, or the `goinav` CLI, does not pull in
sapien or torch until something that needs them is used.
"""

import importlib

_EXPORTS = {
    "Recipe": "goinav_data.recipe",
    "load_recipe": "goinav_data.recipe",
    "RecipeError": "goinav_data.recipe",
    "FORMAT_VERSION": "goinav_data.mcap_io",
    "read_episode": "goinav_data.mcap_io",
    "scan_episode": "goinav_data.mcap_io",
    "build_suite": "goinav_data.suite",
    "write_suite": "goinav_data.suite",
    "read_suite": "goinav_data.suite",
    "generate": "goinav_data.generate",
    "validate": "goinav_data.validate",
    "info": "goinav_data.validate",
    "ClipDataset": "goinav_data.dataset",
    "DatasetError": "goinav_data.dataset",
    "AlignedSampler": "goinav_data.sampler",
    "CycleSampler": "goinav_data.sampler",
    "mix_sampler": "goinav_data.sampler",
    "build_feature_cache": "goinav_data.cache",
    "open_feature_cache": "goinav_data.cache",
    "verify_feature_cache": "goinav_data.cache",
    "FeatureCache": "goinav_data.cache",
    "FeatureCacheError": "goinav_data.cache",
    "load_encoder": "goinav_data.encoders",
    "register_encoder": "goinav_data.encoders",
    "available_encoders": "goinav_data.encoders",
    "FrozenEncoder": "goinav_data.encoders",
    "PixelPoolEncoder": "goinav_data.encoders",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

"""``goinav diagnose``: the paper's latent diagnostics for any world-model checkpoint (A.2.9, A.7, A.8).

Modules: ``metrics`` (pure numpy), ``collect`` (latents through the WorldModel interface),
``ranking`` (CEM ranking quality against the physical oracle), ``analyze`` (the sections and the
warnings), ``report`` (JSON contract, markdown, plots), ``run`` (the whole pass), ``command`` (the
typer verb). The JSON contract: docs/diagnostics.md.
"""

import importlib

_EXPORTS = {
    "diagnose": "eval.diagnose.run",
    "DiagnoseConfig": "eval.diagnose.run",
    "DiagnoseError": "eval.diagnose.run",
    "write_outputs": "eval.diagnose.report",
    "HEADLINES": "eval.diagnose.report",
    "TOP_LEVEL": "eval.diagnose.report",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

"""Planners by name: what turns a world model's predictions into the next action (paper 3.6).

A new planner is one file in this folder: a class with :class:`Planner`'s methods, decorated with
``@register_planner("name", presets={...}, default_preset="...")``. Every module here is imported
on the first lookup, so nothing else needs editing; ``goinav eval --planner name`` then plans with
it. A third-party package registers through the ``goinav.planners`` entry point (name = planner
name, value = the decorated class or a plain factory). CEM (:mod:`eval.cem`) is ``cem``.

Importing this package is light: no planner module (nor torch) is imported before a lookup.
The interface and an example: docs/evaluation.md, section "Planners".
"""

from __future__ import annotations

import importlib
import pkgutil
from collections.abc import Callable, Hashable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

ENTRY_POINT_GROUP = "goinav.planners"
DEFAULT_PLANNER = "cem"


class PlannerError(ValueError):
    """An unknown planner or preset (a one-line message that lists the choices)."""


@runtime_checkable
class Planner(Protocol):
    """A receding-horizon controller over a set of episodes, built as ``factory(model, cfg, **options)``.

    ``model`` is a :class:`eval.cem.PlanningModel`; observations and goals are the model's opaque
    per-episode items. The planner may keep per-episode state between ``begin`` and ``end``.
    """

    def begin(self, key: Hashable, seed_key: tuple[int | str, ...], goal: Any) -> None:
        """Start episode ``key``: seed its randomness from ``seed_key``; ``goal`` is its goal item."""
        ...

    def act(self, keys: Sequence[Hashable], obs: Sequence[Any]) -> Any:
        """The next actions (E, 2), world-frame displacements (torch tensor or array-like)."""
        ...

    def end(self, key: Hashable) -> None:
        """Forget episode ``key``."""
        ...

    def describe(self) -> dict[str, Any] | None:
        """The planner's settings, recorded as run.json ``planner``."""
        ...


@dataclass(frozen=True)
class PlannerSpec:
    """One registered planner."""

    name: str
    """Registry name (``goinav eval --planner``, run.json ``planner_name``)."""
    factory: Callable[..., Any]
    """``factory(model, cfg, **options)`` -> a :class:`Planner`."""
    presets: Mapping[str, Any] = field(default_factory=lambda: {"default": None})
    """Named configurations (``goinav eval --planner-preset``)."""
    default_preset: str = "default"
    """The preset used when none is named."""

    def config(self, preset: str | None = None) -> Any:
        """The configuration of ``preset`` (the default one for None)."""
        preset = self.default_preset if preset is None else preset
        if preset not in self.presets:
            raise PlannerError(
                f"unknown preset {preset!r} of planner {self.name!r} (choose from {', '.join(self.presets)})"
            )
        return self.presets[preset]


_REGISTRY: dict[str, PlannerSpec] = {}
_discovered = False


def register_planner(
    name: str, *, presets: Mapping[str, Any] | None = None, default_preset: str | None = None
) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """Class decorator: register ``factory(model, cfg, **options)`` as planner ``name``."""

    def deco(factory: Callable[..., Any]) -> Callable[..., Any]:
        old = _REGISTRY.get(name)
        # the same class imported again (a reload) may re-register; another one may not take the name
        if old is not None and _qualname(old.factory) != _qualname(factory):
            raise PlannerError(f"planner {name!r} is already registered ({_qualname(old.factory)})")
        ps = dict(presets) if presets is not None else {"default": None}
        default = default_preset if default_preset is not None else next(iter(ps))
        if default not in ps:
            raise PlannerError(f"planner {name!r}: default preset {default!r} is not one of its presets")
        _REGISTRY[name] = PlannerSpec(name, factory, ps, default)
        return factory

    return deco


def unregister_planner(name: str) -> None:
    """Remove an in-process registration (tests)."""
    _REGISTRY.pop(name, None)


def _qualname(obj: Any) -> str:
    return f"{getattr(obj, '__module__', '?')}.{getattr(obj, '__qualname__', repr(obj))}"


def _entry_points() -> dict[str, Any]:
    from importlib.metadata import entry_points

    return {ep.name: ep for ep in entry_points(group=ENTRY_POINT_GROUP)}


def _discover() -> None:
    """Import every planner module of this package once (their decorators register them)."""
    global _discovered
    if _discovered:
        return
    _discovered = True
    for mod in pkgutil.iter_modules(__path__):
        if not mod.name.startswith("_"):
            importlib.import_module(f"{__name__}.{mod.name}")


def planner_names() -> list[str]:
    """Names ``goinav eval --planner`` accepts: this package's planners, in-process ones, entry points."""
    _discover()
    return sorted({*_REGISTRY, *_entry_points()})


def get_planner(name: str) -> PlannerSpec:
    """The registered planner ``name``; a :class:`PlannerError` lists the choices for an unknown one."""
    _discover()
    if name not in _REGISTRY:
        eps = _entry_points()
        if name not in eps:
            raise PlannerError(f"unknown planner {name!r} (choose from {', '.join(planner_names())})")
        try:
            loaded = eps[name].load()  # importing it usually registers it through the decorator
        except Exception as e:  # an entry point's import can fail in many ways
            raise PlannerError(f"planner {name!r} ({eps[name].value}) failed to load: {e}") from None
        if name not in _REGISTRY:
            register_planner(name)(loaded)
    return _REGISTRY[name]


def make_planner(name: str, model: Any, cfg: Any = None, **options: Any) -> Any:
    """Build planner ``name`` over ``model``; ``cfg`` is a configuration object, a preset name, or
    None for the planner's default preset."""
    spec = get_planner(name)
    if cfg is None or isinstance(cfg, str):
        cfg = spec.config(cfg)
    return spec.factory(model, cfg, **options)


__all__ = [
    "DEFAULT_PLANNER",
    "Planner",
    "PlannerError",
    "PlannerSpec",
    "get_planner",
    "make_planner",
    "planner_names",
    "register_planner",
    "unregister_planner",
]

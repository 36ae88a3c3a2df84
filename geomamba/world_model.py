"""The world-model interface and its registry: what the trainer, the checkpoint loader and the planner
ask of a model, and how a model name (``GeoMambaConfig.model``) becomes a class.

A model subclasses :class:`WorldModel` and registers itself with ``@register_model("name")``; the
name is what ``cfg.model`` and every checkpoint's config carry. Models are found in three places:
the built-in modules (GeoMamba-WM and its ablations, DINO-WM), every module of ``geomamba.models``
(drop a file there), and the ``goinav.models`` entry point group of any installed distribution, e.g.
in a lab's own ``pyproject.toml``::

    [project.entry-points."goinav.models"]
    my_wm = "my_lab.wm:MyWM"

Nothing outside this module branches on ``cfg.model``: callers ask the class (``reads_geometry``,
``has_pooled_latent``, ``frozen_geometry``, ``uses_cached_geometry``).
"""

from __future__ import annotations

import copy
import importlib
import pkgutil
from abc import ABC, abstractmethod
from collections.abc import Callable
from typing import ClassVar

import torch
from torch import nn

from geomamba.config import VISION_DIM, GeoMambaConfig
from geomamba.layers import count_parameters
from geomamba.vit import VisionEncoder, pool_patch_tokens

ENTRY_POINT_GROUP = "goinav.models"
# Where the in-tree models live; importing a module runs its @register_model decorators.
BUILTIN_MODULES = ("geomamba.model", "geomamba.baselines")
DROP_IN_PACKAGE = "geomamba.models"


class WorldModel(nn.Module, ABC):
    """An action-conditioned latent world model the trainer trains and the CEM planner plans with.

    Construction: ``Model(cfg, vision=None)``; ``vision`` is the frozen image encoder (uint8 RGB ->
    (B, 256, 384) tokens) when observations come as raw RGB rather than cached tokens. Batches follow
    the contract of ``geomamba.model``. The base class holds the frozen visual input path
    (:meth:`encode_visual`), the checkpoint state, parameter counts and the stage-2 teacher copy.
    """

    name: ClassVar[str] = ""
    """The registry name (set by :func:`register_model`); equals ``cfg.model`` of its configs."""

    reads_geometry: ClassVar[bool] = False
    """True when ``encode_obs``/``encode_goal`` use the prior query: the planning adapter then builds
    the drifted / full-map geometry inputs of the config's ablations for it."""

    has_pooled_latent: ClassVar[bool] = False
    """True when the model plans on one pooled fused latent per frame, the latent ``floor.*``
    regularises (``geomamba.floor``); False for patch-token models such as DINO-WM."""

    def __init__(self, cfg: GeoMambaConfig, vision: VisionEncoder | None = None) -> None:
        super().__init__()
        cfg.validate()
        if cfg.model != self.name:
            raise ValueError(
                f"{type(self).__name__} builds model={self.name!r}, the config names {cfg.model!r} "
                "(geomamba.world_model.build_model picks the class)"
            )
        self.cfg = cfg
        self.vision = vision
        # tiny preset only: a frozen random projection of the 384-wide DINO tokens to a narrow width.
        self.obs_proj = nn.Identity() if cfg.dim == VISION_DIM else nn.Linear(VISION_DIM, cfg.dim, bias=False)
        self.obs_proj.requires_grad_(False)

    # --- what the data side and the trainer ask before a model exists ------------------------------
    @classmethod
    def frozen_geometry(cls, cfg: GeoMambaConfig) -> bool:
        """True when the model holds a frozen geometry encoder whose weights come from stage 0 (or
        ``geometry.weights``), loaded with ``load_geometry_encoder``."""
        return False

    @classmethod
    def uses_cached_geometry(cls, cfg: GeoMambaConfig) -> bool:
        """True when training batches may carry ``z_g`` cached by that frozen encoder instead of
        ``prior`` points (``geomamba.data`` then encodes each query once)."""
        return False

    # --- frozen parts stay frozen ----------------------------------------------------------------
    def train(self, mode: bool = True) -> WorldModel:
        super().train(mode)
        if self.vision is not None:
            self.vision.eval()
        return self

    def frozen_modules(self) -> dict[str, nn.Module]:
        """Modules that never get gradients (named for tests and the parameter report)."""
        out = {"obs_proj": self.obs_proj}
        if self.vision is not None:
            out["vision"] = self.vision
        return out

    def trainable_parameters(self) -> list[nn.Parameter]:
        return [p for p in self.parameters() if p.requires_grad]

    def parameter_counts(self) -> dict[str, int]:
        """Loaded (all, incl. frozen encoders and EMA copies) and trainable parameter counts (A.2.7, A.2.8)."""
        return {"loaded": count_parameters(self), "trainable": count_parameters(self, trainable_only=True)}

    # --- inputs ----------------------------------------------------------------------------------
    def frozen_tokens(self, obs: torch.Tensor) -> torch.Tensor:
        """uint8 (..., 256, 256, 3) images -> the frozen encoder's (..., 256, 384) tokens; tokens pass
        through as float. The first step of ``encode_visual``: two encodings of one image (z_goal and
        H_goal, A.7) share the encoder pass by starting from its tokens."""
        if obs.dtype != torch.uint8:
            return obs.float()
        if self.vision is None:
            raise ValueError(
                f"raw RGB needs a vision encoder: {type(self).__name__}(cfg, vision=load_vision_encoder())"
            )
        lead = obs.shape[:-3]
        return self.vision(obs.reshape(-1, *obs.shape[-3:])).reshape(*lead, -1, VISION_DIM)

    def encode_visual(self, obs: torch.Tensor) -> torch.Tensor:
        """(..., 256, 384) tokens or uint8 (..., 256, 256, 3) images -> (..., N, d): the frozen
        encoder (for RGB, ``frozen_tokens``), ``vision.patch_pool`` and the frozen projection to ``cfg.dim``."""
        tokens = self.frozen_tokens(obs)
        if tokens.shape[-1] != VISION_DIM:
            raise ValueError(f"visual tokens must be {VISION_DIM} wide, got {tuple(tokens.shape)}")
        return self.obs_proj(pool_patch_tokens(tokens, self.cfg.vision.patch_pool))

    # --- training --------------------------------------------------------------------------------
    @abstractmethod
    def compute_losses(
        self, batch: dict[str, torch.Tensor], teacher: WorldModel | None = None
    ) -> dict[str, torch.Tensor]:
        """All losses of one batch: ``loss`` (what to backpropagate) and ``wm`` (the world-model loss
        validation reports); with ``teacher`` (stage 2) a teacher term on the ``aligned`` clips."""

    def update_ema(self) -> None:
        """Called after every optimizer step; models without EMA targets do nothing."""

    def make_teacher(self) -> WorldModel:
        """A frozen copy (eval mode, no gradients) for stage 2 (5.1); the vision encoder is shared."""
        return frozen_copy(self)

    # --- checkpoint round trip (geomamba.train.save_checkpoint / load_model: safetensors) ----------
    def checkpoint_state_dict(self) -> dict[str, torch.Tensor]:
        """Everything but the vision encoder (recorded by its hash instead)."""
        return {k: v for k, v in self.state_dict().items() if not k.startswith("vision.")}

    def load_checkpoint_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        missing, unexpected = self.load_state_dict(state, strict=False)
        missing = [k for k in missing if not k.startswith("vision.")]
        if missing or unexpected:
            raise ValueError(
                f"checkpoint does not match the config (missing {missing[:4]}, unexpected {unexpected[:4]})"
            )

    # --- planning (3.6, A.2.6) -------------------------------------------------------------------
    @abstractmethod
    def encode_obs(
        self,
        obs: torch.Tensor,
        prior: torch.Tensor | None = None,
        z_g: torch.Tensor | None = None,
        state: dict | None = None,
        a_prev: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, dict]:
        """One environment step: obs (B, 256, 384) tokens or uint8 (B, 256, 256, 3), the local prior
        (B, P, 5) or cached z_g, the recurrent ``state`` of the previous call (None at the episode
        start; a dict of (B, ...) tensors) and the action executed since (B, 2). Returns the latent
        the planner starts from, (B, D) or (B, N, D), and the new state."""

    @abstractmethod
    def encode_goal(
        self,
        goal_obs: torch.Tensor,
        goal_prior: torch.Tensor | None = None,
        goal_z_g: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """z_goal of the shape ``encode_obs`` returns, from the goal image (and the prior at the goal)."""

    @abstractmethod
    def rollout(
        self,
        z_context: torch.Tensor,
        actions: torch.Tensor,
        context_actions: torch.Tensor | None = None,
        use_cache: bool = True,
    ) -> torch.Tensor:
        """Predicted latents (Bc, H, ...) for candidate actions (Bc, H, 2) from z_context (B, ...) or
        (B, T0, ...); B = 1 broadcasts. ``use_cache=False`` is the slow reference the fast path must
        reproduce (the naive planner uses it)."""

    # --- diagnostics (``goinav diagnose``, A.2.9): optional views of the parts; None = not exposed --
    def diagnostic_parts(
        self,
        obs: torch.Tensor,
        prior: torch.Tensor | None = None,
        z_g: torch.Tensor | None = None,
        state: dict | None = None,
        a_prev: torch.Tensor | None = None,
    ) -> dict | None:
        """The latents of one :meth:`encode_obs` step by name, for diagnostics: ``z_o`` (B, N, d)
        visual tokens, ``z_g`` and ``z_g_hat`` (B, K, d) raw and corrected geometry, ``h`` (B, K, d)
        the SSM state, ``z_f`` what ``encode_obs`` returns, ``state`` its new state; a part the model
        lacks is None. The default (None) marks a model that exposes none of them."""
        return None

    def fuse(self, z_o: torch.Tensor, z_g_hat: torch.Tensor) -> torch.Tensor | None:
        """z_f (B, d) = the fusion of visual tokens with (corrected) geometry tokens (the geometry
        perturbation test, Table 13); None for a model without a geometry branch."""
        return None

    def hidden_readout(self, z_f: torch.Tensor) -> torch.Tensor | None:
        """The hidden-state summary a (predicted) fused latent implies, through the auxiliary head
        (A.7's hidden CEM targets); None for a model without one."""
        return None

    def hidden_summary(self, h: torch.Tensor) -> torch.Tensor | None:
        """The auxiliary head's target summary of an SSM state (B, K, d) -> (B, d) (3.5); None
        without an SSM."""
        return None

    @staticmethod
    def planning_cost(z_final: torch.Tensor, z_goal: torch.Tensor) -> torch.Tensor:
        """C(zhat_H) = ||zhat_H - z_goal||^2 per candidate (3.6), summed over every latent dimension."""
        return (z_final - z_goal).pow(2).flatten(1).sum(1)


def frozen_copy(model: nn.Module) -> nn.Module:
    """A frozen copy (eval mode, no gradients) of a world model that shares, rather than copies, its
    frozen vision encoder: the stage-2 teacher (5.1, A.2.5)."""
    vision, model.vision = model.vision, None
    try:
        teacher = copy.deepcopy(model)
    finally:
        model.vision = vision
    teacher.vision = vision
    teacher.requires_grad_(False)
    return teacher.eval()


# --- the registry --------------------------------------------------------------------------------

_REGISTRY: dict[str, type[WorldModel]] = {}
_discovered = False


def register_model(name: str) -> Callable[[type[WorldModel]], type[WorldModel]]:
    """Class decorator: register a :class:`WorldModel` subclass as ``name`` (its ``cfg.model``)."""
    if not name or not name.isidentifier():
        raise ValueError(f"model name {name!r} must be a Python identifier")

    def deco(cls: type[WorldModel]) -> type[WorldModel]:
        if not (isinstance(cls, type) and issubclass(cls, WorldModel)):
            raise TypeError(f"@register_model({name!r}) needs a WorldModel subclass, got {cls!r}")
        old = _REGISTRY.get(name)
        # a module imported twice (reload, a test's subprocess) re-registers the same class: fine
        if old is not None and (old.__module__, old.__qualname__) != (cls.__module__, cls.__qualname__):
            raise ValueError(
                f"world model {name!r} is already registered by {old.__module__}.{old.__qualname__}"
            )
        cls.name = name
        _REGISTRY[name] = cls
        return cls

    return deco


def _discover() -> None:
    global _discovered
    if _discovered:
        return
    _discovered = True
    for module in BUILTIN_MODULES:
        importlib.import_module(module)
    package = importlib.import_module(DROP_IN_PACKAGE)
    for info in pkgutil.iter_modules(package.__path__, DROP_IN_PACKAGE + "."):
        importlib.import_module(info.name)


def _entry_points() -> dict:
    from importlib.metadata import entry_points

    return {ep.name: ep for ep in entry_points(group=ENTRY_POINT_GROUP)}


def available_models() -> list[str]:
    """Every model name ``cfg.model`` may take: built-ins, ``geomamba.models``, entry points."""
    _discover()
    return sorted({*_REGISTRY, *_entry_points()})


def is_model_name(name: str) -> bool:
    """Whether ``name`` is registered (the entry points are read only when it is not in-tree)."""
    _discover()
    return name in _REGISTRY or name in _entry_points()


def get_model_class(name: str) -> type[WorldModel]:
    """The class registered as ``name``; ValueError (one line, with the choices) when none is."""
    _discover()
    if name in _REGISTRY:
        return _REGISTRY[name]
    eps = _entry_points()
    if name not in eps:
        raise ValueError(f"unknown world model {name!r}; available: {', '.join(available_models())}")
    try:
        cls = eps[name].load()
    except Exception as exc:  # a third-party import can fail in many ways; say which entry point
        raise ValueError(f"world model {name!r} ({eps[name].value}) failed to load: {exc}") from None
    if not (isinstance(cls, type) and issubclass(cls, WorldModel)):
        raise ValueError(f"world model {name!r} ({eps[name].value}) is not a geomamba WorldModel subclass")
    if cls.name and cls.name != name:
        raise ValueError(f"entry point {name!r} names {cls.__qualname__}, registered as {cls.name!r}")
    return register_model(name)(cls)


def build_model(cfg: GeoMambaConfig, vision: VisionEncoder | None = None) -> WorldModel:
    """The model ``cfg.model`` names, built from ``cfg``."""
    return get_model_class(cfg.model)(cfg, vision)


__all__ = [
    "ENTRY_POINT_GROUP",
    "WorldModel",
    "available_models",
    "build_model",
    "frozen_copy",
    "get_model_class",
    "is_model_name",
    "register_model",
]

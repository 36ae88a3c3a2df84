"""Latent world-model baselines sharing GeoMamba-WM's interfaces (paper 5.2, A.3.3).

- ``DinoWM``: RGB only, frozen DINOv2, predicting the next frame's *patch tokens* (not a pooled latent)
  with the same action-conditioned predictor run over all tokens of the context frames under a
  frame-causal mask (a token sees every token of its own and earlier frames). Its target is the frozen
  encoder's tokens of the next frame; its planning cost is the squared distance of the predicted
  patch tokens to the goal image's tokens. ``vision.patch_pool`` reduces the tokens on CPU presets.
- DINO-WM + Geometry (the "No SSM" ablation of Table 2) is ``GeoMambaWM`` with
  ``dino_wm_geometry_config(cfg)``: frozen geometry encoder, cross-attention fusion, no SSM, no aux.

Same method names as ``GeoMambaWM`` (``compute_losses``, ``update_ema``, ``make_teacher``,
``encode_obs``, ``encode_goal``, ``rollout``, ``planning_cost``) so trainer and planner take either.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from geomamba.config import ABLATIONS, VISION_DIM, GeoMambaConfig, apply_overrides
from geomamba.layers import count_parameters
from geomamba.model import GeoMambaWM, frozen_copy, teacher_loss
from geomamba.predictor import Predictor
from geomamba.vit import VisionEncoder, pool_patch_tokens


def dino_wm_geometry_config(cfg: GeoMambaConfig) -> GeoMambaConfig:
    """DINO-WM + Geometry = the no-SSM GeoMamba-WM (Table 1, Table 2 "No SSM")."""
    return apply_overrides(cfg, ABLATIONS["no_ssm"])


def dino_wm_config(cfg: GeoMambaConfig) -> GeoMambaConfig:
    return apply_overrides(cfg, ABLATIONS["dino_wm"])


class DinoWM(nn.Module):
    def __init__(self, cfg: GeoMambaConfig, vision: VisionEncoder | None = None) -> None:
        super().__init__()
        cfg.validate()
        if cfg.model != "dino_wm":
            raise ValueError("DinoWM needs model=dino_wm (see dino_wm_config)")
        self.cfg = cfg
        self.vision = vision
        d = cfg.dim
        self.obs_proj = nn.Identity() if d == VISION_DIM else nn.Linear(VISION_DIM, d, bias=False)
        self.obs_proj.requires_grad_(False)
        p = cfg.predictor
        self.predictor = Predictor(
            d,
            p.dim,
            p.layers,
            p.heads,
            p.mlp_ratio,
            p.dropout,
            p.window,
            cfg.visual_tokens,
            cfg.planning.max_action,
        )

    def train(self, mode: bool = True) -> DinoWM:
        super().train(mode)
        if self.vision is not None:
            self.vision.eval()
        return self

    def frozen_modules(self) -> dict[str, nn.Module]:
        out = {"obs_proj": self.obs_proj}
        if self.vision is not None:
            out["vision"] = self.vision
        return out

    def trainable_parameters(self) -> list[nn.Parameter]:
        return [p for p in self.parameters() if p.requires_grad]

    def parameter_counts(self) -> dict[str, int]:
        return {"loaded": count_parameters(self), "trainable": count_parameters(self, trainable_only=True)}

    def _visual(self, obs: torch.Tensor) -> torch.Tensor:
        return GeoMambaWM._visual(self, obs)  # same preprocessing: tokens or RGB -> pooled, projected

    def forward(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        obs = batch["tokens"] if "tokens" in batch else batch.get("rgb")
        if obs is None:
            raise ValueError("batch needs 'tokens' or 'rgb'")
        with torch.no_grad():
            z_o = self._visual(obs)  # frozen: (B, T, N, d)
        actions = batch["actions"].float()
        z_hat = self.predictor(z_o[:, :-1], actions)
        return {"z_o": z_o, "z_f": z_o, "z_hat": z_hat, "h": None, "actions": actions}

    def compute_losses(
        self, batch: dict[str, torch.Tensor], teacher: DinoWM | None = None
    ) -> dict[str, torch.Tensor]:
        out = self(batch)
        pred = F.mse_loss(out["z_hat"], out["z_o"][:, 1:])
        losses = {"pred": pred, "wm": pred}
        total = pred
        if teacher is not None:
            with torch.no_grad():
                t_out = teacher(batch)
            tr = self.cfg.train
            # The encoder is frozen and shared, so only the prediction term can differ (5.1).
            lt = teacher_loss(out, t_out, batch["aligned"], 0.0, tr.lambda_p, 0.0)
            losses["teacher"] = lt
            total = total + lt
        losses["loss"] = total
        return losses

    def update_ema(self) -> None:
        """No EMA targets: the frozen encoder is the target (A.3.3)."""

    def make_teacher(self) -> DinoWM:
        return frozen_copy(self)

    def checkpoint_state_dict(self) -> dict[str, torch.Tensor]:
        return {k: v for k, v in self.state_dict().items() if not k.startswith("vision.")}

    def load_checkpoint_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        GeoMambaWM.load_checkpoint_state_dict(self, state)

    @torch.no_grad()
    def encode_obs(
        self, obs: torch.Tensor, prior=None, z_g=None, state=None, a_prev=None
    ) -> tuple[torch.Tensor, dict]:
        """(B, N, d) patch tokens of the observation; geometry arguments are accepted and ignored."""
        return self._visual(obs), {}

    @torch.no_grad()
    def encode_goal(self, goal_obs: torch.Tensor, goal_prior=None, goal_z_g=None) -> torch.Tensor:
        return self._visual(goal_obs)

    @torch.no_grad()
    def rollout(self, z_context, actions, context_actions=None, use_cache: bool = True) -> torch.Tensor:
        return self.predictor.rollout(z_context, actions, context_actions, use_cache)

    planning_cost = staticmethod(GeoMambaWM.planning_cost)


def build_model(cfg: GeoMambaConfig, vision: VisionEncoder | None = None) -> nn.Module:
    """The model ``cfg.model`` names: GeoMambaWM (and its ablations) or DinoWM."""
    return DinoWM(cfg, vision) if cfg.model == "dino_wm" else GeoMambaWM(cfg, vision)


__all__ = ["DinoWM", "build_model", "dino_wm_config", "dino_wm_geometry_config", "pool_patch_tokens"]

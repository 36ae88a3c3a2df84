"""Latent world-model baselines sharing GeoMamba-WM's interfaces (paper 5.2, A.3.3).

- ``DinoWM``: RGB only, frozen DINOv2, predicting the next frame's *patch tokens* (not a pooled latent)
  with the same action-conditioned predictor run over all tokens of the context frames under a
  frame-causal mask (a token sees every token of its own and earlier frames). Its target is the frozen
  encoder's tokens of the next frame; its planning cost is the squared distance of the predicted
  patch tokens to the goal image's tokens. ``vision.patch_pool`` reduces the tokens on CPU presets.
- DINO-WM + Geometry (the "No SSM" ablation of Table 2) is ``GeoMambaWM`` with
  ``dino_wm_geometry_config(cfg)``: frozen geometry encoder, cross-attention fusion, no SSM, no aux.

Both are ``geomamba.world_model.WorldModel``s, registered as ``dino_wm`` and ``geomamba``, so trainer
and planner take either.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from geomamba.config import ABLATIONS, GeoMambaConfig, apply_overrides
from geomamba.model import teacher_loss
from geomamba.predictor import Predictor, open_loop_loss
from geomamba.vit import VisionEncoder, pool_patch_tokens
from geomamba.world_model import WorldModel, build_model, register_model


def dino_wm_geometry_config(cfg: GeoMambaConfig) -> GeoMambaConfig:
    """DINO-WM + Geometry = the no-SSM GeoMamba-WM (Table 1, Table 2 "No SSM")."""
    return apply_overrides(cfg, ABLATIONS["no_ssm"])


def dino_wm_config(cfg: GeoMambaConfig) -> GeoMambaConfig:
    return apply_overrides(cfg, ABLATIONS["dino_wm"])


@register_model("dino_wm")
class DinoWM(WorldModel):
    """DINO-WM (A.3.3): the frozen encoder's patch tokens, predicted token by token; no geometry."""

    def __init__(self, cfg: GeoMambaConfig, vision: VisionEncoder | None = None) -> None:
        super().__init__(cfg, vision)  # config check and the frozen visual path (dino_wm_config)
        p = cfg.predictor
        self.predictor = Predictor(
            cfg.dim,
            p.dim,
            p.layers,
            p.heads,
            p.mlp_ratio,
            p.dropout,
            p.window,
            cfg.visual_tokens,
            cfg.planning.max_action,
        )

    def forward(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        obs = batch["tokens"] if "tokens" in batch else batch.get("rgb")
        if obs is None:
            raise ValueError("batch needs 'tokens' or 'rgb'")
        with torch.no_grad():
            z_o = self.encode_visual(obs)  # frozen: (B, T, N, d)
        actions = batch["actions"].float()
        z_hat = self.predictor(z_o[:, :-1], actions)
        return {"z_o": z_o, "z_f": z_o, "z_hat": z_hat, "h": None, "actions": actions}

    def compute_losses(
        self, batch: dict[str, torch.Tensor], teacher: DinoWM | None = None
    ) -> dict[str, torch.Tensor]:
        out = self(batch)
        pred = F.mse_loss(out["z_hat"], out["z_o"][:, 1:])
        wm = pred
        losses = {"pred": pred}
        if self.cfg.predictor.rollout_weight > 0:
            rollout = open_loop_loss(self.predictor, out["z_o"], out["actions"], out["z_o"])
            wm = wm + self.cfg.predictor.rollout_weight * rollout
            losses["rollout"] = rollout
        losses["wm"] = wm
        total = wm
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

    # No update_ema: there are no EMA targets, the frozen encoder is the target (A.3.3).

    @torch.no_grad()
    def encode_obs(
        self, obs: torch.Tensor, prior=None, z_g=None, state=None, a_prev=None
    ) -> tuple[torch.Tensor, dict]:
        """(B, N, d) patch tokens of the observation; geometry arguments are accepted and ignored."""
        return self.encode_visual(obs), {}

    @torch.no_grad()
    def diagnostic_parts(self, obs, prior=None, z_g=None, state=None, a_prev=None) -> dict:
        """Only visual tokens: they are z_o and the planning latent z_f alike (no geometry, no SSM)."""
        z = self.encode_visual(obs)
        return {"z_o": z, "z_g": None, "z_g_hat": None, "h": None, "z_f": z, "state": {}}

    @torch.no_grad()
    def encode_goal(self, goal_obs: torch.Tensor, goal_prior=None, goal_z_g=None) -> torch.Tensor:
        return self.encode_visual(goal_obs)

    @torch.no_grad()
    def rollout(self, z_context, actions, context_actions=None, use_cache: bool = True) -> torch.Tensor:
        return self.predictor.rollout(z_context, actions, context_actions, use_cache)


__all__ = ["DinoWM", "build_model", "dino_wm_config", "dino_wm_geometry_config", "pool_patch_tokens"]

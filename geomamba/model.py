"""GeoMamba-WM: frozen encoders, SSM geometry corrector, fusion, predictor, aux head, EMA targets, losses
and the planning interface (paper 3, 5.1, A.2.1-A.2.6). Pure torch: it sees tensors, never files
(except the geometry-encoder weights it is handed by ``load_geometry_encoder``).

Batch: visual ``tokens`` (B, T, 256, 384) or ``rgb`` (B, T, 256, 256, 3); geometry ``prior``
(B, T, P, 5) or cached ``z_g`` (B, T, K, d); ``actions`` (B, T - 1, 2), metres; ``aligned`` (B,)
in stage 2. Loss: L = ||zhat_{t+1} - z_target_{t+1}||^2 + 0.05 L_aux^pred + L_aux^enc
(+ L_teacher in stage 2; + the latent floor of ``geomamba.floor`` where ``floor.*`` > 0, not in the
paper), the target an EMA fusion of observation and uncorrected geometry.

The batch contract and the objective in full: docs/model.md, section "GeoMamba-WM".
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from geomamba.aux import AuxHead, hidden_target
from geomamba.config import GeoMambaConfig
from geomamba.corrector import GeometryCorrector
from geomamba.ema import EMA
from geomamba.floor import covariance_penalty, variance_floor
from geomamba.fusion import build_fusion, pool
from geomamba.pointenc import GeometryEncoder, encoder_state, select_points
from geomamba.predictor import KVCache, Predictor, open_loop_loss
from geomamba.vit import VisionEncoder
from geomamba.world_model import WorldModel, register_model


def masked_mean(per_sample: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of ``per_sample`` (B,) over the samples where ``mask`` (B,) is true; 0 if none is."""
    m = mask.to(per_sample.dtype)
    return (per_sample * m).sum() / m.sum().clamp_min(1.0)


def _per_sample_mse(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    # float32 whatever autocast made of the latents (train.precision = bf16); a no-op for fp32
    return (a.float() - b.float()).pow(2).flatten(1).mean(1)


def teacher_loss(
    student: dict[str, torch.Tensor],
    teacher: dict[str, torch.Tensor],
    aligned: torch.Tensor,
    lambda_e: float = 1.0,
    lambda_p: float = 1.0,
    lambda_h: float = 0.1,
) -> torch.Tensor:
    """L_teacher (5.1, A.2.5) over aligned samples only:
    lambda_e ||z_f^S - z_f^T||^2 + lambda_p ||zhat^S - zhat^T||^2 + lambda_h ||H^S - H^T||^2.
    The hidden term is dropped for models without an SSM. Non-aligned samples contribute nothing
    (no value, no gradient)."""
    per = lambda_e * _per_sample_mse(student["z_f"], teacher["z_f"].detach())
    per = per + lambda_p * _per_sample_mse(student["z_hat"], teacher["z_hat"].detach())
    if student.get("h") is not None and teacher.get("h") is not None:
        per = per + lambda_h * _per_sample_mse(student["h"], teacher["h"].detach())
    aligned = aligned.to(per.device).bool()
    # where() rather than a multiply: non-aligned rows must not leak NaN/inf gradients either.
    per = torch.where(aligned, per, torch.zeros_like(per))
    return masked_mean(per, aligned)


@register_model("geomamba")
class GeoMambaWM(WorldModel):
    """The world model. ``cfg`` selects the paper's model or any ablation (``geomamba.config.ABLATIONS``);
    DINO-WM + Geometry is the ``no_ssm`` ablation."""

    reads_geometry = True
    has_pooled_latent = True

    def __init__(self, cfg: GeoMambaConfig, vision: VisionEncoder | None = None) -> None:
        super().__init__(cfg, vision)  # the frozen visual path first: parameter order = RNG draw order
        d, g = cfg.dim, cfg.geometry
        self.geometry = GeometryEncoder.from_config(cfg)
        if g.frozen:
            self.geometry.requires_grad_(False)
        self.null_geometry = None
        if cfg.corrector.observation_only:
            # Observation-only SSM (Table 2): no map reaches the model; the SSM starts from learned tokens.
            self.null_geometry = nn.Parameter(torch.randn(g.tokens, d) * 0.02)
        c = cfg.corrector
        self.corrector = (
            GeometryCorrector(d, g.tokens, c.heads, c.mlp_ratio, c.dropout, c.alpha_init, c.gamma)
            if c.enabled
            else None
        )
        self.fusion = build_fusion(
            cfg.fusion.kind, d, cfg.fusion.heads, cfg.fusion.mlp_ratio, cfg.fusion.dropout
        )
        self.fusion_ema = EMA(self.fusion, cfg.ema.fusion_rate)
        needs_ssm_ema = self.corrector is not None and (cfg.aux.enabled or cfg.target.corrected)
        self.corrector_ema = EMA(self.corrector, cfg.ema.hidden_rate) if needs_ssm_ema else None
        p = cfg.predictor
        self.predictor = Predictor(
            d, p.dim, p.layers, p.heads, p.mlp_ratio, p.dropout, p.window, 1, cfg.planning.max_action
        )
        self.aux_head = AuxHead(d, cfg.aux.hidden, d) if cfg.aux.enabled else None

    @classmethod
    def frozen_geometry(cls, cfg: GeoMambaConfig) -> bool:
        return cfg.geometry.frozen

    @classmethod
    def uses_cached_geometry(cls, cfg: GeoMambaConfig) -> bool:
        # the observation-only SSM reads no map at all, so there is nothing to cache
        return cfg.geometry.frozen and not cfg.corrector.observation_only

    # --- frozen parts stay frozen ----------------------------------------------------------------
    def train(self, mode: bool = True) -> GeoMambaWM:
        super().train(mode)
        if self.cfg.geometry.frozen:
            self.geometry.eval()
        return self

    def frozen_modules(self) -> dict[str, nn.Module]:
        out = super().frozen_modules()
        if self.cfg.geometry.frozen:
            out["geometry"] = self.geometry
        return out

    def load_geometry_encoder(self, state: dict[str, torch.Tensor]) -> None:
        """Load stage-0 encoder weights (keys of ``GeometryEncoder``, or ``encoder.*`` of the autoencoder)."""
        self.geometry.load_state_dict(encoder_state(state), strict=True)

    # --- inputs ----------------------------------------------------------------------------------
    def _geometry(
        self, prior: torch.Tensor | None, z_g: torch.Tensor | None, lead: tuple[int, ...]
    ) -> torch.Tensor:
        if self.null_geometry is not None:
            return self.null_geometry.expand(*lead, *self.null_geometry.shape)
        if z_g is not None:
            if not self.cfg.geometry.frozen:
                raise ValueError("a jointly trained geometry encoder needs raw prior points, not cached z_g")
            return z_g.float()
        if prior is None:
            raise ValueError("geometry input missing: give prior points or cached z_g")
        # A full 1024-point query (planning) meets the subset the data side trained on (pointenc).
        prior = select_points(prior, self.cfg.geometry.points)
        if self.cfg.geometry.frozen:
            with torch.no_grad():
                return self.geometry(prior)
        return self.geometry(prior)

    # --- clips -----------------------------------------------------------------------------------
    def forward(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Encode a clip and predict: returns z_o (B,T,N,d), z_g, h, z_g_hat (B,T,K,d), z_f (B,T,d),
        z_hat (B,T-1,d) (predictions of frames 1..T-1); h is None without an SSM."""
        obs = batch["tokens"] if "tokens" in batch else batch.get("rgb")
        if obs is None:
            raise ValueError("batch needs 'tokens' or 'rgb'")
        actions = batch["actions"].float()
        z_o = self.encode_visual(obs)
        b, t = z_o.shape[:2]
        if actions.shape[:2] != (b, t - 1):
            raise ValueError(f"actions must be (B, T-1, 2) = ({b}, {t - 1}, 2), got {tuple(actions.shape)}")
        z_g = self._geometry(batch.get("prior"), batch.get("z_g"), (b, t))
        h = None
        z_g_hat = z_g
        if self.corrector is not None:
            h, z_g_hat = self.corrector.scan(z_g, z_o, actions, reset_state=self.cfg.corrector.reset_state)
        z_f = pool(self.fusion(z_o.flatten(0, 1), z_g_hat.flatten(0, 1))).view(b, t, -1)
        z_hat = self.predictor(z_f[:, :-1], actions)
        return {
            "z_o": z_o,
            "z_g": z_g,
            "h": h,
            "z_g_hat": z_g_hat,
            "z_f": z_f,
            "z_hat": z_hat,
            "actions": actions,
        }

    @torch.no_grad()
    def targets(self, out: dict[str, torch.Tensor]) -> dict[str, torch.Tensor | None]:
        """Stop-gradient targets: z_target (B,T,d) from the EMA fusion, h_ema (B,T,K,d) from the EMA SSM."""
        z_o, z_g = out["z_o"].detach(), out["z_g"].detach()
        b, t = z_o.shape[:2]
        h_ema = None
        geo = z_g
        if self.corrector_ema is not None:
            h_ema, z_corr = self.corrector_ema.shadow.scan(
                z_g, z_o, out["actions"], reset_state=self.cfg.corrector.reset_state
            )
            if self.cfg.target.corrected:
                geo = z_corr
        z_target = pool(self.fusion_ema(z_o.flatten(0, 1), geo.flatten(0, 1))).view(b, t, -1)
        return {"z_target": z_target, "h_ema": h_ema}

    def compute_losses(
        self, batch: dict[str, torch.Tensor], teacher: GeoMambaWM | None = None
    ) -> dict[str, torch.Tensor]:
        """All losses of one batch; ``loss`` is what to backpropagate. With ``teacher`` (stage 2) the
        teacher loss is added on the clips flagged ``aligned``."""
        out = self(batch)
        tgt = self.targets(out)
        pred = F.mse_loss(out["z_hat"], tgt["z_target"][:, 1:])
        losses = {"pred": pred}
        wm = pred
        if self.cfg.predictor.rollout_weight > 0:
            rollout = open_loop_loss(self.predictor, out["z_f"], out["actions"], tgt["z_target"])
            wm = wm + self.cfg.predictor.rollout_weight * rollout
            losses["rollout"] = rollout
        total_extra = pred.new_zeros(())
        if self.aux_head is not None:
            hbar = hidden_target(tgt["h_ema"])
            aux_pred = self.aux_head.predicted_loss(out["z_hat"], hbar[:, 1:])
            aux_enc = self.aux_head.encoded_loss(out["z_f"], hbar)
            wm = wm + self.cfg.aux.weight * aux_pred
            total_extra = total_extra + aux_enc
            losses.update(aux_pred=aux_pred, aux_enc=aux_enc)
            if self.cfg.aux.coupled:
                coupled = self.aux_head.predicted_loss(out["z_f"], hbar)  # head stopped, reaches fusion + SSM
                total_extra = total_extra + self.cfg.aux.coupled_weight * coupled
                losses["aux_coupled"] = coupled
        floor = self.cfg.floor
        if floor.active:
            # over the clip's frames too: B x T latents, the encoded states the planner compares
            z = out["z_f"].flatten(0, 1)
            lf = floor.variance * variance_floor(z, floor.std) + floor.covariance * covariance_penalty(z)
            total_extra = total_extra + lf
            losses["floor"] = lf
        losses["wm"] = wm
        total = wm + total_extra
        if teacher is not None:
            aligned = batch.get("aligned")
            if aligned is None:
                raise ValueError("the teacher loss needs batch['aligned'] (B,) bool")
            with torch.no_grad():
                t_out = teacher(batch)
            tr = self.cfg.train
            lt = teacher_loss(out, t_out, aligned, tr.lambda_e, tr.lambda_p, tr.lambda_h)
            losses["teacher"] = lt
            total = total + lt
        losses["loss"] = total
        return losses

    @torch.no_grad()
    def update_ema(self) -> None:
        """Call after every optimizer step."""
        self.fusion_ema.update(self.fusion)
        if self.corrector_ema is not None:
            self.corrector_ema.update(self.corrector)

    # --- planning (3.6, A.2.6) -------------------------------------------------------------------
    @torch.no_grad()
    def encode_obs(
        self,
        obs: torch.Tensor,
        prior: torch.Tensor | None = None,
        z_g: torch.Tensor | None = None,
        state: dict | None = None,
        a_prev: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, dict]:
        """One environment step: obs (B, 256, 384) tokens or uint8 (B, 256, 256, 3), the local prior
        (B, P, 5) or cached z_g (B, K, d), the SSM ``state`` from the previous call (None at the
        episode start) and the action executed since (B, 2). Returns z_f (B, d) and the new state."""
        parts = self.diagnostic_parts(obs, prior, z_g, state, a_prev)
        return parts["z_f"], parts["state"]

    @torch.no_grad()
    def diagnostic_parts(self, obs, prior=None, z_g=None, state=None, a_prev=None) -> dict:
        """encode_obs's step with its parts named (WorldModel.diagnostic_parts); same arithmetic."""
        z_o = self.encode_visual(obs)
        b = z_o.shape[0]
        geo = self._geometry(prior, z_g, (b,))
        h, z_hat, new_state = None, geo, {}
        if self.corrector is not None:
            if state is None or self.cfg.corrector.reset_state:
                h_prev = self.corrector.init_state(geo)
            else:
                h_prev = state["h"]
            if a_prev is None:
                a_prev = torch.zeros(b, 2, device=z_o.device)
            h, z_hat = self.corrector(h_prev, geo, z_o, a_prev.float())
            new_state["h"] = h
        # the observation-only SSM has no map: its learned start tokens are not a geometry latent
        raw = None if self.null_geometry is not None else geo
        z_f = pool(self.fusion(z_o, z_hat))
        return {"z_o": z_o, "z_g": raw, "z_g_hat": z_hat, "h": h, "z_f": z_f, "state": new_state}

    @torch.no_grad()
    def fuse(self, z_o: torch.Tensor, z_g_hat: torch.Tensor) -> torch.Tensor:
        return pool(self.fusion(z_o, z_g_hat))

    @torch.no_grad()
    def hidden_readout(self, z_f: torch.Tensor) -> torch.Tensor | None:
        return None if self.aux_head is None else self.aux_head(z_f)

    @torch.no_grad()
    def hidden_summary(self, h: torch.Tensor) -> torch.Tensor | None:
        return None if self.corrector is None else hidden_target(h)

    @torch.no_grad()
    def encode_goal(
        self,
        goal_obs: torch.Tensor,
        goal_prior: torch.Tensor | None = None,
        goal_z_g: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """z_goal (B, d): the goal observation fused with the static-map query at the goal (A.2.6),
        uncorrected, by the online fusion (or its EMA copy when planning.goal_fusion = ema)."""
        z_o = self.encode_visual(goal_obs)
        geo = self._geometry(goal_prior, goal_z_g, (z_o.shape[0],))
        fusion = self.fusion_ema if self.cfg.planning.goal_fusion == "ema" else self.fusion
        return pool(fusion(z_o, geo))

    @torch.no_grad()
    def rollout(
        self,
        z_context: torch.Tensor,
        actions: torch.Tensor,
        context_actions: torch.Tensor | None = None,
        use_cache: bool = True,
    ) -> torch.Tensor:
        """Predicted fused latents (Bc, H, d) for candidate actions (Bc, H, 2) from z_context (B, T0, d)
        or (B, d) (B = 1 broadcasts to the candidates); see ``Predictor.rollout``."""
        return self.predictor.rollout(z_context, actions, context_actions, use_cache)


__all__ = ["GeoMambaWM", "KVCache", "masked_mean", "teacher_loss"]

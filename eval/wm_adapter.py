"""Adapters from world models to the planner's :class:`eval.cem.PlanningModel` protocol.

- :class:`PredictorPlanningModel` wraps any action-conditioned causal predictor with the interface
  ``forward(z_seq (B, T, D), a_seq (B, T, 2)) -> (B, T, D)`` (output t predicts z_{t+1}) and the
  incremental one ``init_cache(B)`` / ``step(z_t (B, D), a_t (B, 2), cache) -> z_{t+1} (B, D)``.
  Observations and goals are latents (D,) already encoded; the fast rollout steps the KV cache, the
  naive one re-runs ``forward`` on the whole (windowed) sequence at every horizon step.
- :class:`StandInPredictor` is a predictor of the paper's shape (A.2.3: 384 -> 256, four causal
  blocks, four heads, expansion four, AdaLN action conditioning, 256 -> 384) with that interface. It
  exists so the planner can be tested and benchmarked without ``geomamba``; evaluation of a trained
  model uses ``geomamba``'s predictor through the same adapter.
- :class:`WorldModelPlanning` runs a trained world model (any ``geomamba.world_model.WorldModel``,
  through that interface only) in the loop; it also realises the checkpoint config's geometry-input
  ablations at planning time (A.5.3 full map, A.5.4 odometry drift, see the class docstring).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from eval.cem import terminal_cost
from goinav_sim.constants import MAX_ACTION


class _AdaLNBlock(nn.Module):
    """Pre-norm causal self-attention + feed-forward block, both modulated by the action (AdaLN)."""

    def __init__(self, dim: int, heads: int, mlp_ratio: int, dropout: float) -> None:
        super().__init__()
        self.heads = heads
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=False)
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.norm2 = nn.LayerNorm(dim, elementwise_affine=False)
        self.fc1 = nn.Linear(dim, dim * mlp_ratio)
        self.fc2 = nn.Linear(dim * mlp_ratio, dim)
        self.ada = nn.Linear(dim, 6 * dim)
        self.drop = nn.Dropout(dropout)

    def _split(self, x: torch.Tensor) -> torch.Tensor:
        b, t, d = x.shape
        return x.view(b, t, self.heads, d // self.heads).transpose(1, 2)

    def _attend(self, x, c, k_prev=None, v_prev=None, mask=None, window=None):
        s1, c1, g1, s2, c2, g2 = self.ada(F.silu(c)).chunk(6, dim=-1)
        h = self.norm1(x) * (1 + c1) + s1
        q, k, v = (self._split(u) for u in self.qkv(h).chunk(3, dim=-1))
        if k_prev is not None:
            k = torch.cat([k_prev, k], dim=2)[:, :, -window:]
            v = torch.cat([v_prev, v], dim=2)[:, :, -window:]
        a = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        b, _, t, dh = a.shape
        x = x + g1 * self.drop(self.proj(a.transpose(1, 2).reshape(b, t, self.heads * dh)))
        h = self.norm2(x) * (1 + c2) + s2
        x = x + g2 * self.drop(self.fc2(self.drop(F.gelu(self.fc1(h)))))
        return x, k, v

    def forward(self, x: torch.Tensor, c: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        return self._attend(x, c, mask=mask)[0]

    def step(self, x: torch.Tensor, c: torch.Tensor, cache: dict, window: int) -> torch.Tensor:
        x, cache["k"], cache["v"] = self._attend(x, c, cache.get("k"), cache.get("v"), window=window)
        return x


class StandInPredictor(nn.Module):
    """Action-conditioned causal transformer of the paper's predictor shape (A.2.3), random init.

    No absolute position embedding: order comes from the causal mask alone. ``window`` frames of
    context: ``forward`` uses a banded causal mask (frame t attends to frames t - window + 1 .. t) and
    ``step`` keeps the last ``window`` keys and values, so both compute the same function (a learned
    absolute embedding would shift every cached key when the window slides). Note that this is
    sliding-window attention, not DINO-WM's re-run on the truncated last ``window`` frames: in a
    multi-layer model only the former can be cached exactly.
    """

    def __init__(
        self,
        latent_dim: int = 384,
        dim: int = 256,
        layers: int = 4,
        heads: int = 4,
        mlp_ratio: int = 4,
        dropout: float = 0.1,
        window: int = 8,
    ) -> None:
        super().__init__()
        self.window = window
        self.inp = nn.Linear(latent_dim, dim)
        self.act = nn.Sequential(nn.Linear(2, dim), nn.SiLU(), nn.Linear(dim, dim))
        self.blocks = nn.ModuleList(_AdaLNBlock(dim, heads, mlp_ratio, dropout) for _ in range(layers))
        self.norm = nn.LayerNorm(dim)
        self.out = nn.Linear(dim, latent_dim)

    def forward(self, z_seq: torch.Tensor, a_seq: torch.Tensor) -> torch.Tensor:
        """(B, T, D), (B, T, 2) -> (B, T, D); output t predicts z_{t+1}; causal within the sequence."""
        t = z_seq.shape[1]
        x = self.inp(z_seq)
        c = self.act(a_seq / MAX_ACTION)
        # Banded causal mask: each frame sees itself and the window - 1 before it, as the KV cache does.
        mask = torch.ones(t, t, dtype=torch.bool, device=z_seq.device).tril().triu(-(self.window - 1))
        for blk in self.blocks:
            x = blk(x, c, mask)
        return self.out(self.norm(x))

    def init_cache(self, batch: int) -> list[dict]:
        return [{} for _ in self.blocks]

    def step(self, z_t: torch.Tensor, a_t: torch.Tensor, cache: list[dict]) -> torch.Tensor:
        """One incremental step: (B, D), (B, 2) -> prediction of z_{t+1} (B, D); extends ``cache``."""
        x = self.inp(z_t[:, None])
        c = self.act(a_t[:, None] / MAX_ACTION)
        for blk, blk_cache in zip(self.blocks, cache, strict=True):
            x = blk.step(x, c, blk_cache, self.window)
        return self.out(self.norm(x))[:, 0]


def _step(predictor: nn.Module, z: torch.Tensor, a: torch.Tensor, cache: Any) -> tuple[torch.Tensor, Any]:
    """``step`` of either style: returning (prediction, new cache) (geomamba) or the prediction with
    the cache extended in place (the stand-in)."""
    out = predictor.step(z, a, cache)
    return out if isinstance(out, tuple) else (out, cache)


class PredictorPlanningModel:
    """:class:`eval.cem.PlanningModel` over a predictor; observations and goals are latents of any
    shape (D,) or (N, D) (patch tokens, DINO-WM), already encoded. The cost sums over all of it.

    The naive rollout re-runs ``forward`` on the whole sequence so far at every horizon step; any
    context window is the predictor's business (its ``forward`` mask and its cache must agree).
    """

    def __init__(self, predictor: nn.Module) -> None:
        self.predictor = predictor.eval()
        p = next(predictor.parameters())
        self.device = p.device
        self.action_dtype = p.dtype

    def _stack(self, items: Sequence[Any]) -> torch.Tensor:
        return torch.stack([torch.as_tensor(z, device=self.device, dtype=self.action_dtype) for z in items])

    def encode(self, obs: Sequence[Any]) -> torch.Tensor:
        return self._stack(obs)

    def encode_goal(self, goals: Sequence[Any]) -> torch.Tensor:
        return self._stack(goals)

    @staticmethod
    def _repeat(state: torch.Tensor, n: int) -> torch.Tensor:
        e = state.shape[0]
        return state[:, None].expand(e, n, *state.shape[1:]).reshape(e * n, *state.shape[1:])

    @torch.no_grad()
    def rollout(self, state: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        e, n, h, _ = actions.shape
        z = self._repeat(state, n)
        a = actions.reshape(e * n, h, -1)
        cache = self.predictor.init_cache(e * n)
        for t in range(h):
            z, cache = _step(self.predictor, z, a[:, t], cache)
        return z.view(e, n, *z.shape[1:])

    @torch.no_grad()
    def rollout_naive(self, state: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        e, n, h, _ = actions.shape
        zs = [self._repeat(state, n)]
        a = actions.reshape(e * n, h, -1)
        for t in range(h):
            out = self.predictor(torch.stack(zs, dim=1), a[:, : t + 1])
            zs.append(out[:, -1])
        return zs[-1].view(e, n, *zs[-1].shape[1:])


def geomamba_predictor(seed: int = 0, preset: str = "paper", perturb_zero_init: float = 0.02) -> nn.Module:
    """``geomamba``'s predictor at a config preset, random init (for tests and the benchmark).

    Its AdaLN-Zero gates start at zero, which makes an untrained predictor ignore the action, so
    every candidate would cost the same and the planner comparison would be vacuous. With
    ``perturb_zero_init`` > 0 the zero-initialised layers get N(0, sd) weights, as a trained model's
    are non-zero. Raises ImportError when geomamba is not available.
    """
    from geomamba.config import preset as config_preset
    from geomamba.predictor import Predictor

    cfg = config_preset(preset)
    p = cfg.predictor
    torch.manual_seed(seed)
    pred = Predictor(
        cfg.dim, p.dim, p.layers, p.heads, p.mlp_ratio, p.dropout, p.window, 1, cfg.planning.max_action
    )
    if perturb_zero_init > 0:
        g = torch.Generator().manual_seed(seed + 1)
        with torch.no_grad():
            for prm in pred.parameters():
                if prm.abs().sum() == 0:
                    prm.copy_(torch.randn(prm.shape, generator=g) * perturb_zero_init)
    return pred.eval()


def goal_prior_query(job: Any, geometry_input: str = "local"):
    """The geometry input (1024, 5) at the job's goal, from its map (A.2.6: z_goal fuses the goal
    observation with the static-map point cloud centred at the goal): the local prior query, or the
    full map (A.5.3) for ``geometry.input = full_world | full_agent``. Never drifted: the goal
    position is given, odometry drift is an error of the agent's own estimate (A.5.4)."""
    from geomamba.data import prior_inputs

    return prior_inputs(job["map_boxes"], [[float(job["goal_x"]), float(job["goal_z"])]], geometry_input)[0]


class WorldModelPlanning(PredictorPlanningModel):
    """A ``geomamba.world_model.WorldModel`` (GeoMamba-WM, DINO-WM, a registered third-party model) as
    the closed-loop planner's model, used only through that interface: ``encode_obs``,
    ``encode_goal``, ``rollout`` (``use_cache=False`` for the naive planner), ``planning_cost``,
    ``reads_geometry`` and ``cfg``.

    Per episode it keeps the SSM corrector's state and the action executed since the last
    observation (3.3, A.2.1), so each real observation is encoded exactly once: DINOv2, the geometry
    encoder, the corrector and the fusion run in :meth:`observation_items` (batched over the
    episodes of a block); the CEM then plans from the fused latent. The goal latent fuses the goal
    image with the static-map query at the goal position (A.2.6).

    Geometry input (the model's ``cfg``, i.e. the checkpoint's config). Default (``geometry.input =
    local``, ``odometry.infer_radius = 0``): the simulator's own observation ``obs["prior"]`` and the
    goal query :func:`goal_prior_query`, nothing else. Otherwise the adapter builds the input itself
    from the job's map (``job["map_boxes"]``) with ``geomamba.data.prior_inputs``, the very function
    the training loader uses: at the observation after b blocks it takes the agent position
    ``info["position"]`` plus the drift offset delta_b of ``geomamba.drift.rollout_drift(seed, job,
    max_blocks + 1, infer_radius, sigma)`` (A.5.4; seeded from the rollout's (seed, layout id, job
    id), so a (job, seed) gives the same bytes in every run and whatever the batching) and queries the
    1 m local prior there, or the full map in the world or agent frame (A.5.3, the agent frame
    centred on the drifted position). The goal input is never drifted (odometry drift is an error
    of the agent's own position estimate; the goal position is given): the local query or the full
    map at the true goal. "Ours + Noisy Inference" (Table 17) of an already trained model: set the
    drift on its config before planning, ``wm.cfg = apply_overrides(wm.cfg, ["odometry.infer_radius=0.1"])``
    (the run's ``model_config`` then records it).

    Precision: the forward passes (encoders, corrector, fusion, predictor rollouts) run at
    ``precision`` (default: the config's ``planning.precision``; ``geomamba.precision``: bfloat16
    autocast where the device has it, else fp32 with one logged line); latents and SSM states leave
    as float32 and :meth:`cost` is float64, so only the forward arithmetic changes.

    Ranking target (``target``, default the config's ``planning.target``; A.7, Table 23): "fused" is
    3.6's ``planning_cost`` against z_goal. "hidden" and "fused_hidden" also take the goal's SSM
    summary H_goal (the goal image and map query with a fresh state, as z_goal) and add
    ``||hidden_readout(zhat_H) - H_goal||^2``; the goal item is then ``[z_goal, H_goal]``.
    """

    TARGETS = ("fused", "fused_hidden", "hidden")

    def __init__(self, wm: nn.Module, precision: str | None = None, target: str | None = None) -> None:
        # no super().__init__: the rollouts go through wm.rollout, not through a bare predictor
        self.wm = wm.eval()
        p = next(wm.parameters())
        self.device = p.device
        self.action_dtype = p.dtype
        self._mem: dict[Any, dict] = {}
        cfg = getattr(wm, "cfg", None)
        if precision is None:  # the config's planning.precision (a model without one: fp32)
            precision = str(getattr(getattr(cfg, "planning", None), "precision", "fp32"))
        # what the forward passes run at: the request where the device computes bfloat16, else fp32
        self.precision = "fp32"
        if precision != "fp32":
            from geomamba.precision import resolve

            self.precision = resolve(precision, self.device, what="planning.precision")
        geo = getattr(cfg, "geometry", None)
        odo = getattr(cfg, "odometry", None)
        self.geometry_input = str(getattr(geo, "input", "local"))
        self.drift_radius = float(getattr(odo, "infer_radius", 0.0))
        self.drift_sigma = float(getattr(odo, "sigma", 0.0))
        self.target = str(target or getattr(getattr(cfg, "planning", None), "target", "fused"))
        if self.target not in self.TARGETS:
            raise ValueError(f"planning target {self.target!r}: expected one of {', '.join(self.TARGETS)}")
        # only a model that reads geometry gets the built inputs (DINO-WM ignores them)
        self.builds_geometry = bool(wm.reads_geometry) and (
            self.geometry_input != "local" or self.drift_radius > 0.0
        )

    def modules(self) -> list[nn.Module]:
        return [self.wm]

    def _autocast(self):
        """The context of every forward pass: bfloat16 autocast at ``precision`` bf16, else none."""
        if self.precision == "fp32":
            import contextlib

            return contextlib.nullcontext()
        from geomamba.precision import autocast

        return autocast(self.precision, self.device)

    def _full(self, z: torch.Tensor) -> torch.Tensor:
        """``z`` in the parameters' dtype: latents and SSM states leave the autocast region as fp32
        (no-op at fp32), so everything kept between calls and the costs see full-width numbers."""
        return z.to(self.action_dtype) if z.is_floating_point() else z

    @torch.no_grad()
    def rollout(self, state: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        e, n, h, _ = actions.shape
        with self._autocast():
            z = self.wm.rollout(self._repeat(state, n), actions.reshape(e * n, h, -1), use_cache=True)[:, -1]
        return self._full(z).view(e, n, *z.shape[1:])

    @torch.no_grad()
    def rollout_naive(self, state: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        e, n, h, _ = actions.shape
        with self._autocast():
            z = self.wm.rollout(self._repeat(state, n), actions.reshape(e * n, h, -1), use_cache=False)[:, -1]
        return self._full(z).view(e, n, *z.shape[1:])

    def cost(self, z_h: torch.Tensor, z_goal: torch.Tensor) -> torch.Tensor:
        """The planning cost of final latents (E, N, ...) against goal items (E, ...) at ``target``:
        (E, N) in float64, as ``eval.cem`` ranks candidates."""
        from geomamba.world_model import WorldModel

        e, n = z_h.shape[:2]
        if self.target == "fused" and self.wm.planning_cost is WorldModel.planning_cost:  # not overridden
            return terminal_cost(z_h, z_goal)  # 3.6's L2 by broadcasting: no goal copy per candidate
        flat = z_h.flatten(0, 1)
        goal = self._repeat(z_goal.to(torch.float64), n)
        if self.target == "fused":
            return self.wm.planning_cost(flat.to(torch.float64), goal).view(e, n)
        width = z_h.shape[-1]  # the goal item is [z_goal, H_goal] along the last axis
        with torch.no_grad():
            readout = self.wm.hidden_readout(self._full(flat)).to(torch.float64)
        total = (readout - goal[..., width:]).pow(2).flatten(1).sum(1)
        if self.target == "fused_hidden":
            total = total + self.wm.planning_cost(flat.to(torch.float64), goal[..., :width])
        return total.view(e, n)

    def _goal_hidden(self, rgb: torch.Tensor, prior: torch.Tensor) -> torch.Tensor:
        """H_goal (1, d_h): the goal's SSM hidden summary, fresh state (A.7); a ValueError for a
        model without an SSM or an aux head."""
        parts = self.wm.diagnostic_parts(rgb, prior)
        h = None if parts is None or parts.get("h") is None else self.wm.hidden_summary(parts["h"])
        if h is None or self.wm.hidden_readout(parts["z_f"]) is None:
            raise ValueError(
                f"planning target {self.target}: the model has no SSM hidden state or aux head (A.7)"
            )
        return h

    def _images(self, arrays) -> torch.Tensor:
        import numpy as np

        return torch.as_tensor(np.stack([np.asarray(a) for a in arrays]), device=self.device)

    def _floats(self, arrays) -> torch.Tensor:
        import numpy as np

        return torch.as_tensor(
            np.stack([np.asarray(a, dtype=np.float32) for a in arrays]), device=self.device
        )

    @torch.no_grad()
    def observation_items(
        self, keys: Sequence[Any], obs: Sequence[Any], infos: Sequence[Any]
    ) -> list[torch.Tensor]:
        out: list[torch.Tensor | None] = [None] * len(keys)
        fresh = [i for i, k in enumerate(keys) if self._mem.get(k, {}).get("state") is None]
        going = [i for i in range(len(keys)) if i not in fresh]
        for group in (fresh, going):
            if not group:
                continue
            rgb = self._images([obs[i]["rgb"] for i in group])
            prior = self._floats([self.observation_prior(keys[i], obs[i], infos[i]) for i in group])
            state = a_prev = None
            if group is going:
                mems = [self._mem[keys[i]] for i in group]
                state = {k: torch.cat([m["state"][k] for m in mems]) for k in mems[0]["state"]} or None
                a_prev = torch.stack([m["a_prev"] for m in mems])
            with self._autocast():
                z, new_state = self.wm.encode_obs(rgb, prior=prior, state=state, a_prev=a_prev)
            z = self._full(z)
            for j, i in enumerate(group):
                mem = self._mem.setdefault(keys[i], {})
                mem["state"] = {k: self._full(v[j : j + 1]) for k, v in new_state.items()}
                out[i] = z[j]
        return out

    def observation_prior(self, key: Any, obs: Any, info: Any) -> np.ndarray:
        """The geometry input (1024, 5) the encoder gets for this observation (class docstring)."""
        if not self.builds_geometry:
            return obs["prior"]
        mem = self._mem.get(key)
        if mem is None or "map_boxes" not in mem:
            raise RuntimeError(f"episode {key!r}: observation before goal_item (no job map)")
        block = int(info["block"])
        offsets = mem["drift"]
        if not 0 <= block < len(offsets):
            raise ValueError(f"episode {key!r}: block {block} beyond the drift walk of {len(offsets)} steps")
        pos = np.asarray(info["position"], dtype=np.float64) + offsets[block]
        from geomamba.data import prior_inputs

        return prior_inputs(mem["map_boxes"], pos[None], self.geometry_input)[0]

    def observation_item(self, key: Any, obs: Any, info: Any) -> torch.Tensor:
        return self.observation_items([key], [obs], [info])[0]

    def observe_action(self, key: Any, action) -> None:
        self._mem.setdefault(key, {})["a_prev"] = torch.as_tensor(
            action, dtype=torch.float32, device=self.device
        )

    @torch.no_grad()
    def goal_item(self, key: Any, job: Any, obs: Any, info: Any) -> torch.Tensor:
        self._mem[key] = {"state": None, "a_prev": None}
        if self.builds_geometry:
            from geomamba.drift import rollout_drift
            from goinav_sim.constants import MAX_BLOCKS

            steps = int(job.get("max_blocks", MAX_BLOCKS)) + 1  # reset + one observation per block
            self._mem[key]["map_boxes"] = list(job["map_boxes"])
            self._mem[key]["drift"] = rollout_drift(
                int(key[1]), job, steps, self.drift_radius, self.drift_sigma
            )
        goal_prior = goal_prior_query(job, self.geometry_input if self.builds_geometry else "local")
        rgb, prior = self._images([obs["goal_rgb"]]), self._floats([goal_prior])
        with self._autocast():
            if self.target != "fused":  # z_goal and H_goal read one set of the goal image's tokens
                rgb = self.wm.frozen_tokens(rgb)
            z_goal = self._full(self.wm.encode_goal(rgb, goal_prior=prior))
            if self.target != "fused":
                z_goal = torch.cat([z_goal, self._full(self._goal_hidden(rgb, prior))], -1)
        return z_goal[0]

    def end_episode(self, key: Any) -> None:
        self._mem.pop(key, None)


class RegistryVision(nn.Module):
    """A frozen encoder from goinav_data's registry (``goinav.encoders``) as the model's vision
    module: uint8 (B, 256, 256, 3) -> float32 tokens (B, N, D). Lets a run trained on another
    registered encoder's feature cache plan with exactly the tokens it was trained on."""

    def __init__(self, name: str) -> None:
        super().__init__()
        from goinav_data.encoders import load_encoder

        self.encoder = load_encoder(name)
        self.encoder_id = self.encoder.encoder_id
        self.weight_sha256 = self.encoder.weight_sha256()

    @torch.no_grad()
    def forward(self, rgb: torch.Tensor) -> torch.Tensor:
        tokens = self.encoder.encode(rgb.detach().cpu().numpy())
        return torch.as_tensor(np.asarray(tokens, dtype=np.float32), device=rgb.device)

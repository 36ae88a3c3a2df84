"""Cross-Entropy Method planning in a learned latent space (paper 3.6 and A.2.6).

Minimises ``C(z_hat_H) = ||z_hat_H - z_goal||^2`` over H-step sequences of planar displacements:
``num_candidates`` Gaussian samples per round, projected onto the 0.4 m disk, refitted to the
``num_elites`` cheapest for ``iterations`` rounds; the plan is the final elites' mean, executed one
action at a time with replanning (:class:`RecedingHorizonCEM`). Following DINO-WM: the mean is
always a candidate, the std is the unbiased one floored at ``min_std``, and the plan's tail warm
starts the next solve. :func:`solve` batches environments and candidates through an incremental
:meth:`PlanningModel.rollout`; :func:`solve_naive` is the reference. Each environment draws its noise
from its own CPU ``torch.Generator``, so a plan depends only on its seed.

The DINO-WM choices and the measured fast-vs-naive agreement: docs/evaluation.md, section "CEM planner".
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from typing import Any, Protocol, runtime_checkable

import torch

from goinav_sim.constants import MAX_ACTION


@dataclass(frozen=True)
class CEMConfig:
    """CEM hyper-parameters. Defaults are the paper's (A.2.6); see :data:`PRESETS`."""

    num_candidates: int = 256
    """Candidate action sequences per round (A.2.6: 256)."""
    num_elites: int = 25
    """Cheapest candidates kept per round (A.2.6: 25)."""
    iterations: int = 5
    """Sampling and refitting rounds per solve (A.2.6: 5)."""
    horizon: int = 8
    """Planned action blocks (A.2.6: 8)."""
    init_std: float = 0.15
    """Initial per-component standard deviation of the sampling Gaussian, metres (A.2.6: 0.15)."""
    min_std: float = 0.01
    """Floor of the refitted standard deviation, metres (A.2.6: 0.01)."""
    max_action: float = MAX_ACTION
    """Radius of the action disk every sample is projected onto, metres (A.1.1, A.2.6: 0.4)."""
    warm_start: bool = True
    """Start each solve from the shifted tail of the previous plan (DINO-WM's MPC)."""
    include_mean: bool = True
    """Candidate 0 of every round is the current mean (DINO-WM's CEM)."""
    action_dim: int = 2
    """Planar displacement (dx, dz)."""

    def __post_init__(self) -> None:
        if not 1 <= self.num_elites <= self.num_candidates:
            raise ValueError("need 1 <= num_elites <= num_candidates")
        if self.num_elites < 2:
            raise ValueError("num_elites must be >= 2 to refit a standard deviation")
        if self.iterations < 1 or self.horizon < 1:
            raise ValueError("iterations and horizon must be >= 1")
        if not 0 < self.min_std <= self.init_std:
            raise ValueError("need 0 < min_std <= init_std")
        if self.max_action <= 0:
            raise ValueError("max_action must be positive")

    @property
    def model_evals_per_action(self) -> int:
        """Transition predictions per solve: iterations x candidates x horizon (A.2.7)."""
        return self.iterations * self.num_candidates * self.horizon

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


PRESETS: dict[str, CEMConfig] = {
    # A.2.6 exactly: 5 x 256 x 8 = 10,240 transition predictions per action.
    "paper": CEMConfig(),
    # Two shared CPU cores: a quarter of the candidates (the elite fraction kept near the paper's
    # 10 %) and three rounds: 3 x 64 x 8 = 1,536 predictions per action, 6.7x fewer than `paper`.
    # The horizon stays the paper's 8 (A.2.6); the `cpu` models' rollouts forget their start by then
    # (see `cpu-h4`).
    "cpu": CEMConfig(num_candidates=64, num_elites=8, iterations=3),
    # `cpu` with half the horizon, 768 predictions per action: the `cpu` GeoMamba-WM's rollouts
    # forget where they start by h = 8 but not by h = 4 (`goinav diagnose` context_use), so its
    # terminal cost at h = 8 ranks action sequences the same at every state (docs/evaluation.md,
    # "The h = 8 rollout forgets where it starts"). Chosen on the validation jobs.
    "cpu-h4": CEMConfig(num_candidates=64, num_elites=8, iterations=3, horizon=4),
    # Smoke tests and the demo only: 2 x 32 x 8 = 512 predictions per action.
    "tiny": CEMConfig(num_candidates=32, num_elites=4, iterations=2),
}


def get_preset(name: str, **overrides: Any) -> CEMConfig:
    """The named preset (``paper``, ``cpu``, ``tiny``), optionally with fields replaced."""
    if name not in PRESETS:
        raise ValueError(f"unknown planner preset {name!r} (choose from {', '.join(PRESETS)})")
    return replace(PRESETS[name], **overrides) if overrides else PRESETS[name]


@runtime_checkable
class PlanningModel(Protocol):
    """What the planner needs from a world model. Observations and goals are opaque per-environment
    items (whatever the model's adapter needs: RGB, prior query, corrector memory, ...); the planner
    only batches them in lists.
    """

    def encode(self, obs: Sequence[Any]) -> Any:
        """Encode E current observations once: the state the rollouts start from (opaque)."""
        ...

    def encode_goal(self, goals: Sequence[Any]) -> torch.Tensor:
        """Encode E goals: ``z_goal`` of shape (E, D) (or (E, N, D) for token latents)."""
        ...

    def rollout(self, state: Any, actions: torch.Tensor) -> torch.Tensor:
        """Fast rollout: actions (E, N, H, 2) -> predicted final latents z_H (E, N, D)."""
        ...

    def rollout_naive(self, state: Any, actions: torch.Tensor) -> torch.Tensor:
        """Reference rollout, recomputing the whole sequence at every step; same shapes as
        :meth:`rollout`."""
        ...

    # Optional: ``cost(z_H (E, N, ...), z_goal (E, ...)) -> (E, N)`` float64, the model's own ranking
    # cost (eval.wm_adapter.WorldModelPlanning: planning_cost, A.7's targets); without it, 3.6's L2.


@dataclass
class CEMResult:
    """One solve. ``plan`` (E, H, 2): the mean of the final elites; ``action`` (E, 2): its first
    step, the one to execute; ``cost`` (E,): the cheapest final-round cost (float64)."""

    plan: torch.Tensor
    action: torch.Tensor
    cost: torch.Tensor


TraceFn = Callable[[int, int | None, dict[str, torch.Tensor]], None]
"""``trace(iteration, env_index or None for a batched round, tensors)``; tensors are ``candidates``
(E, N, H, 2), ``finals`` (E, N, ...) the model's final predicted latents they were ranked by, ``costs``
(E, N), ``elite_idx`` (E, K), ``mean`` and ``std`` (E, H, 2) after the refit. For tests and
diagnostics only."""


def seed_generator(*key: int | str) -> torch.Generator:
    """A CPU ``torch.Generator`` seeded from a tuple of ints and strings (e.g. the evaluation seed
    and the job id). The hash makes seeds of different keys unrelated and stable across runs."""
    digest = hashlib.sha256(repr(tuple(key)).encode()).digest()
    g = torch.Generator(device="cpu")
    g.manual_seed(int.from_bytes(digest[:8], "little") & ((1 << 63) - 1))
    return g


def project_to_disk(actions: torch.Tensor, radius: float) -> torch.Tensor:
    """Project planar actions (..., 2) onto the disk ``|a| <= radius`` (radial scaling)."""
    norm = torch.linalg.vector_norm(actions, dim=-1, keepdim=True)
    scale = torch.clamp(radius / torch.clamp(norm, min=1e-12), max=1.0)
    return actions * scale


def shift_plan(plan: torch.Tensor) -> torch.Tensor:
    """Warm start for the next solve (DINO-WM's MPC): drop the executed first step, pad with zeros."""
    return torch.cat([plan[..., 1:, :], torch.zeros_like(plan[..., :1, :])], dim=-2)


def _initial_mean(cfg: CEMConfig, n_envs: int, init_mean: torch.Tensor | None, device, dtype):
    shape = (n_envs, cfg.horizon, cfg.action_dim)
    if init_mean is None or not cfg.warm_start:
        return torch.zeros(shape, device=device, dtype=dtype)
    if tuple(init_mean.shape) != shape:
        raise ValueError(f"init_mean has shape {tuple(init_mean.shape)}, expected {shape}")
    return init_mean.to(device=device, dtype=dtype).clone()


def _sample(cfg: CEMConfig, mean: torch.Tensor, std: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
    """Candidates (E, N, H, 2) from the per-env Gaussian and standard-normal noise, projected."""
    cand = mean[:, None] + std[:, None] * noise
    if cfg.include_mean:
        cand[:, 0] = mean
    return project_to_disk(cand, cfg.max_action)


def terminal_cost(z_h: torch.Tensor, z_goal: torch.Tensor) -> torch.Tensor:
    """||z_H - z_goal||^2 in float64, summed over every latent dimension: (E, N, ...), (E, ...) -> (E, N)."""
    diff = z_h.to(torch.float64) - z_goal.to(torch.float64)[:, None]
    return (diff * diff).flatten(2).sum(-1)


def _model_costs(model: Any, z_h: torch.Tensor, z_goal: torch.Tensor) -> torch.Tensor:
    """The candidates' costs (E, N): the model's ``cost`` where it has one, else :func:`terminal_cost`."""
    cost = getattr(model, "cost", None)
    return terminal_cost(z_h, z_goal) if cost is None else cost(z_h, z_goal)


def _refit(cfg: CEMConfig, cand: torch.Tensor, costs: torch.Tensor):
    """Elites by a stable sort of the costs; their mean and floored unbiased sd."""
    elite_idx = torch.sort(costs, dim=1, stable=True).indices[:, : cfg.num_elites]
    idx = elite_idx.to(cand.device)[:, :, None, None].expand(-1, -1, cfg.horizon, cfg.action_dim)
    elites = torch.gather(cand, 1, idx)
    mean = elites.mean(dim=1)
    std = elites.std(dim=1).clamp(min=cfg.min_std)
    best = torch.gather(costs, 1, elite_idx[:, :1])[:, 0]
    return elite_idx, mean, std, best


def _model_device_dtype(model: Any) -> tuple[torch.device, torch.dtype]:
    device = getattr(model, "device", None)
    dtype = getattr(model, "action_dtype", None) or torch.float32
    return (torch.device(device) if device is not None else torch.device("cpu")), dtype


def _check_generators(generators: Sequence[torch.Generator], n_envs: int) -> None:
    if len(generators) != n_envs:
        raise ValueError(f"need one generator per environment ({n_envs}), got {len(generators)}")


@torch.no_grad()
def solve(
    model: PlanningModel,
    cfg: CEMConfig,
    obs: Sequence[Any],
    goals: Sequence[Any] | None,
    generators: Sequence[torch.Generator],
    *,
    z_goal: torch.Tensor | None = None,
    init_mean: torch.Tensor | None = None,
    trace: TraceFn | None = None,
) -> CEMResult:
    """Fast batched CEM over E environments (A.2.6).

    ``obs`` and ``goals`` are lists of E per-environment items for the model; ``z_goal`` (E, D) may
    be passed instead of ``goals`` when the caller has already encoded them. ``generators``: one
    CPU generator per environment (advanced in place). ``init_mean`` (E, H, 2): warm start.
    """
    n_envs = len(obs)
    _check_generators(generators, n_envs)
    device, dtype = _model_device_dtype(model)
    state = model.encode(obs)
    if z_goal is None:
        if goals is None:
            raise ValueError("pass goals or z_goal")
        z_goal = model.encode_goal(goals)
    mean = _initial_mean(cfg, n_envs, init_mean, device, dtype)
    std = torch.full_like(mean, cfg.init_std)
    shape = (cfg.num_candidates, cfg.horizon, cfg.action_dim)
    best = torch.zeros(n_envs, dtype=torch.float64)
    for it in range(cfg.iterations):
        noise = torch.stack([torch.randn(shape, generator=g, dtype=dtype) for g in generators])
        cand = _sample(cfg, mean, std, noise.to(device))
        finals = model.rollout(state, cand)
        costs = _model_costs(model, finals, z_goal)
        elite_idx, mean, std, best = _refit(cfg, cand, costs)
        if trace is not None:
            trace(it, None, {"candidates": cand, "finals": finals, "costs": costs, "elite_idx": elite_idx,
                             "mean": mean, "std": std})  # fmt: skip
    return CEMResult(plan=mean, action=mean[:, 0].clone(), cost=best.cpu())


@torch.no_grad()
def solve_naive(
    model: PlanningModel,
    cfg: CEMConfig,
    obs: Sequence[Any],
    goals: Sequence[Any] | None,
    generators: Sequence[torch.Generator],
    *,
    z_goal: torch.Tensor | None = None,
    init_mean: torch.Tensor | None = None,
    trace: TraceFn | None = None,
) -> CEMResult:
    """Reference CEM: one environment at a time, the observation re-encoded in every round and the
    predictor re-run on the whole sequence at every horizon step. Same arguments and, for the same
    generators, the same noise as :func:`solve`."""
    n_envs = len(obs)
    _check_generators(generators, n_envs)
    device, dtype = _model_device_dtype(model)
    plans, costs_out = [], []
    shape = (cfg.num_candidates, cfg.horizon, cfg.action_dim)
    for e in range(n_envs):
        zg = model.encode_goal([goals[e]]) if z_goal is None else z_goal[e : e + 1]
        mean = _initial_mean(cfg, 1, None if init_mean is None else init_mean[e : e + 1], device, dtype)
        std = torch.full_like(mean, cfg.init_std)
        best = torch.zeros(1, dtype=torch.float64)
        for it in range(cfg.iterations):
            state = model.encode([obs[e]])
            noise = torch.randn(shape, generator=generators[e], dtype=dtype)[None]
            cand = _sample(cfg, mean, std, noise.to(device))
            finals = model.rollout_naive(state, cand)
            costs = _model_costs(model, finals, zg)
            elite_idx, mean, std, best = _refit(cfg, cand, costs)
            if trace is not None:
                trace(it, e, {"candidates": cand, "finals": finals, "costs": costs, "elite_idx": elite_idx,
                              "mean": mean, "std": std})  # fmt: skip
        plans.append(mean)
        costs_out.append(best.cpu())
    plan = torch.cat(plans)
    return CEMResult(plan=plan, action=plan[:, 0].clone(), cost=torch.cat(costs_out))


class RecedingHorizonCEM:
    """Receding-horizon control over a changing set of environments (paper 3.6, A.2.6); the
    ``cem`` planner of :mod:`eval.planners`.

    Keeps, per episode key, its generator and (with ``warm_start``) the previous plan. Each call of
    :meth:`act` solves all given episodes in one batch (or one at a time with ``naive=True``) and
    returns the first action of each plan.
    """

    def __init__(self, model: PlanningModel, cfg: CEMConfig, *, naive: bool = False) -> None:
        self.model = model
        self.cfg = cfg
        self.naive = naive
        self._gen: dict[Any, torch.Generator] = {}
        self._plan: dict[Any, torch.Tensor] = {}
        self._z_goal: dict[Any, torch.Tensor] = {}

    def begin(self, key: Any, seed_key: tuple[int | str, ...], goal: Any) -> None:
        """Start an episode: seed its generator from ``seed_key``; encode its goal once (the goal
        latent does not change within an episode)."""
        self._gen[key] = seed_generator(*seed_key)
        self._plan.pop(key, None)
        self._z_goal[key] = self.model.encode_goal([goal])[0]

    def end(self, key: Any) -> None:
        for d in (self._gen, self._plan, self._z_goal):
            d.pop(key, None)

    def describe(self) -> dict[str, Any]:
        """run.json ``planner``: the configuration."""
        return self.cfg.to_dict()

    @property
    def model_evals_per_action(self) -> int:
        """Transition predictions per action (A.2.7)."""
        return self.cfg.model_evals_per_action

    def act(self, keys: Sequence[Any], obs: Sequence[Any], trace: TraceFn | None = None) -> torch.Tensor:
        """First actions (E, 2) for the episodes ``keys`` given their current observations."""
        device, dtype = _model_device_dtype(self.model)
        init = None
        if self.cfg.warm_start and any(k in self._plan for k in keys):
            # Episodes without a previous plan (just started) start from zeros, as DINO-WM's do.
            zeros = torch.zeros(self.cfg.horizon, self.cfg.action_dim, device=device, dtype=dtype)
            init = torch.stack([shift_plan(self._plan[k]) if k in self._plan else zeros for k in keys])
        fn = solve_naive if self.naive else solve
        res = fn(
            self.model,
            self.cfg,
            obs,
            None,
            [self._gen[k] for k in keys],
            z_goal=torch.stack([self._z_goal[k] for k in keys]),
            init_mean=init,
            trace=trace,
        )
        for i, k in enumerate(keys):
            self._plan[k] = res.plan[i]
        return res.action


class PointMassModel:
    """Analytic world model for tests: the latent is the position, ``z_{t+1} = z_t + a_t``, with
    optional axis-aligned walls the point cannot enter (a step into a wall is cancelled, like a
    collision). Observations and goals are (x, z) positions."""

    def __init__(
        self, walls: Sequence[tuple[float, float, float, float]] = (), device: str | torch.device = "cpu"
    ):
        self.walls = torch.tensor(list(walls), dtype=torch.float32).reshape(-1, 4)  # x0, z0, x1, z1
        self.device = torch.device(device)
        self.n_encode = 0
        self.n_rollout_steps = 0

    def encode(self, obs):
        self.n_encode += len(obs)
        return torch.as_tensor([list(o) for o in obs], dtype=torch.float32, device=self.device)

    def encode_goal(self, goals):
        return torch.as_tensor([list(g) for g in goals], dtype=torch.float32, device=self.device)

    def _step(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        nxt = z + a
        if len(self.walls):
            w = self.walls.to(z.device)
            inside = (
                (nxt[..., None, 0] >= w[:, 0])
                & (nxt[..., None, 0] <= w[:, 2])
                & (nxt[..., None, 1] >= w[:, 1])
                & (nxt[..., None, 1] <= w[:, 3])
            ).any(-1)
            nxt = torch.where(inside[..., None], z, nxt)
        return nxt

    def rollout(self, state, actions):
        z = state[:, None, :].expand(-1, actions.shape[1], -1)
        for t in range(actions.shape[2]):
            z = self._step(z, actions[:, :, t])
            self.n_rollout_steps += 1
        return z

    def rollout_naive(self, state, actions):
        # The sequence from the start again for every step, as a full-sequence predictor would.
        z_final = None
        for t in range(1, actions.shape[2] + 1):
            z = state[:, None, :].expand(-1, actions.shape[1], -1)
            for s in range(t):
                z = self._step(z, actions[:, :, s])
            z_final = z
        return z_final

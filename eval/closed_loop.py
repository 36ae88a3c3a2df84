"""Closed-loop evaluation: every (job, seed) of a suite played in ``goinav_sim`` by a policy
(paper 3.6, 4, A.1.6, A.1.7, A.2.7).

A rollout is ``env.reset(seed=seed, options={"job": job})`` and one action block per policy decision
until ``terminated`` (success) or ``truncated`` (``max_blocks``). Output in ``results/<run>``:
``rollouts.parquet`` (one row per (job_id, seed), suite then seed order), ``run.json`` (with
``costs`` and ``runtime``) and, with ``record``, one MCAP file per rollout. Resumable through
``rollouts.partial.jsonl``; a resume may widen the selection but never narrow it. Policies
(:class:`OraclePolicy`, :class:`RandomPolicy`, :class:`PlannerPolicy`) are batched; ``workers`` > 1
runs rollouts in that many processes.

The format: docs/contracts.md, section "Rollouts and results"; columns, resume rules and workers:
docs/evaluation.md, section "Closed-loop evaluation".
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from eval.score import sha256_file  # the suite hash the scorer checks, computed by the scorer's own code
from goinav_data.generate import write_atomic
from goinav_sim import constants as C
from goinav_sim.seeding import name_key

FORMAT = "goinav-rollouts/1"
RANDOM_SALT = 0x7A11D0
SIDE_CAR = "rollouts.partial.jsonl"

EpisodeKey = tuple[str, int]  # (job_id, seed)


# ------------------------------------------------------------------------------------------ policies


class Policy(Protocol):
    """A batched closed-loop policy. ``begin``/``end`` bracket an episode; ``act`` returns one
    world-frame displacement (norm <= 0.4 m) per given episode, shape (B, 2)."""

    name: str

    def begin(self, key: EpisodeKey, job: Mapping, obs: Mapping, info: Mapping) -> None: ...

    def act(
        self, keys: Sequence[EpisodeKey], obs: Sequence[Mapping], infos: Sequence[Mapping]
    ) -> np.ndarray: ...

    def end(self, key: EpisodeKey) -> None: ...

    def describe(self) -> dict[str, Any]: ...


def _xz(info: Mapping) -> tuple[float, float]:
    p = info["position"]
    return float(p[0]), float(p[1])


ORACLE_STALL_EPS = 0.02  # m per block: moving less than this while commanding a step counts as stalled
ORACLE_STALL_BLOCKS = 3


@dataclass
class _OracleEpisode:
    job: dict
    seed: int
    act: Callable[[tuple[float, float], int], np.ndarray]
    through_curtain: bool
    last: tuple[float, float] | None = None
    last_cmd: float = 0.0
    stalled: int = 0


class OraclePolicy:
    """Privileged shortest path on the PHYSICAL scene (A.1.5 oracle, A.1.7 geodesic): A* around the
    rigid boxes, followed closed-loop from the measured position. Unlike the data-collection detours
    (which keep the curtain blocked so that passing through it is left to the contact probes), the
    evaluation oracle treats the deformable curtain as passable, as the scorer's geodesic does; the
    dynamic obstacle is ignored (no space-time planning). A sanity check of the whole pipeline.

    The curtain is passable only where its slats can swing: with an obstacle right behind it the
    slats jam. So when the route through the curtain stalls (less than ``ORACLE_STALL_EPS`` of motion
    for ``ORACLE_STALL_BLOCKS`` blocks while commanding a step), the oracle falls back to the detour
    with the curtain blocked (``goinav_sim.policies`` "shortest"), followed from where it stands.
    """

    name = "oracle"

    def __init__(self, curtain_passable: bool = True) -> None:
        self.curtain_passable = curtain_passable
        self._eps: dict[EpisodeKey, _OracleEpisode] = {}

    @staticmethod
    def _blocked_detour(job: dict, seed: int):
        from goinav_sim.policies import make_policy

        return make_policy("shortest", job, seed).act

    def begin(self, key, job, obs, info):
        from goinav_sim.oracle import WaypointFollower, plan_route
        from goinav_sim.policies import FOLLOW_TOLERANCE

        job = dict(job)
        seed = int(key[1])
        if self.curtain_passable and job.get("deformable"):
            try:
                follower = WaypointFollower(
                    plan_route(job, "shortest", blocking=("rigid",)), tolerance=FOLLOW_TOLERANCE
                )
                self._eps[key] = _OracleEpisode(job, seed, lambda pos, block: follower.act(pos), True)
                return
            except ValueError:  # no route with the curtain open: take the blocked one
                pass
        self._eps[key] = _OracleEpisode(job, seed, self._blocked_detour(job, seed), False)

    def _act_one(self, ep: _OracleEpisode, pos: tuple[float, float], block: int) -> np.ndarray:
        if ep.through_curtain and ep.last is not None and ep.last_cmd > 0.1:
            moved = math.hypot(pos[0] - ep.last[0], pos[1] - ep.last[1])
            ep.stalled = ep.stalled + 1 if moved < ORACLE_STALL_EPS else 0
            if ep.stalled >= ORACLE_STALL_BLOCKS:
                ep.act, ep.through_curtain = self._blocked_detour(ep.job, ep.seed), False
        a = np.asarray(ep.act(pos, block), dtype=np.float64)
        ep.last, ep.last_cmd = pos, float(np.hypot(*a))
        return a

    def act(self, keys, obs, infos):
        out = np.zeros((len(keys), 2))
        for i, (k, info) in enumerate(zip(keys, infos, strict=True)):
            out[i] = self._act_one(self._eps[k], _xz(info), int(info.get("block", 0)))
        return out

    def end(self, key):
        self._eps.pop(key, None)

    def describe(self):
        return {"policy": self.name, "curtain_passable": self.curtain_passable}


class RandomPolicy:
    """Uniform over the 0.4 m action disk (the floor), seeded per (seed, job)."""

    name = "random"

    def __init__(self) -> None:
        self._rng: dict[EpisodeKey, np.random.Generator] = {}

    def begin(self, key, job, obs, info):
        self._rng[key] = np.random.default_rng([RANDOM_SALT, int(key[1]), name_key(key[0])])

    def act(self, keys, obs, infos):
        out = np.zeros((len(keys), 2))
        for i, k in enumerate(keys):
            u, v = self._rng[k].random(2)
            r, th = C.MAX_ACTION * math.sqrt(u), 2.0 * math.pi * v
            out[i] = (r * math.cos(th), r * math.sin(th))
        return out

    def end(self, key):
        self._rng.pop(key, None)

    def describe(self):
        return {"policy": self.name}


class PlannerPolicy:
    """CEM over a world model (paper 3.6, A.2.6), receding horizon, batched over episodes.

    ``model`` is a :class:`eval.cem.PlanningModel` that also turns simulator observations into its
    items: ``observation_item(key, obs, info)`` or the batched ``observation_items(keys, obs, infos)``
    (it may keep per-episode memory, e.g. the SSM
    corrector's hidden state and the previous action), ``goal_item(key, job, obs, info)`` and
    optionally ``end_episode(key)`` and ``modules()`` (for ``params_loaded``).
    """

    name = "planner"

    def __init__(self, model: Any, cfg: Any, *, naive: bool = False, meta: Mapping | None = None) -> None:
        from eval.cem import RecedingHorizonCEM

        self.model = model
        self.cfg = cfg
        self.ctl = RecedingHorizonCEM(model, cfg, naive=naive)
        self.meta = dict(meta or {})

    def begin(self, key, job, obs, info):
        self.ctl.begin(key, (int(key[1]), str(key[0])), self.model.goal_item(key, job, obs, info))

    def act(self, keys, obs, infos):
        if hasattr(self.model, "observation_items"):  # one batched encoder pass for all episodes
            items = self.model.observation_items(list(keys), list(obs), list(infos))
        else:
            items = [self.model.observation_item(k, o, i) for k, o, i in zip(keys, obs, infos, strict=True)]
        import torch

        actions = self.ctl.act(list(keys), items).detach().to("cpu", dtype=torch.float64).numpy()
        if hasattr(self.model, "observe_action"):
            for k, a in zip(keys, actions, strict=True):
                self.model.observe_action(k, a)
        return actions

    def end(self, key):
        self.ctl.end(key)
        if hasattr(self.model, "end_episode"):
            self.model.end_episode(key)

    def describe(self):
        return {"policy": self.name, "planner": self.cfg.to_dict(), **self.meta}


POLICY_NAMES = ("oracle", "random")


def make_reference_policy(name: str) -> Policy:
    """``oracle`` or ``random``."""
    if name == "oracle":
        return OraclePolicy()
    if name == "random":
        return RandomPolicy()
    raise ValueError(f"unknown reference policy {name!r} (choose from {', '.join(POLICY_NAMES)})")


@dataclass(frozen=True)
class ReferencePolicyFactory:
    """Picklable factory of a reference policy (for ``workers`` > 1)."""

    name: str

    def __call__(self) -> Policy:
        return make_reference_policy(self.name)


# ------------------------------------------------------------------------------------------- suite


SUITES = ("aligned", "inconsistent", "all")


def load_suite(
    path: str | Path, suite: str = "all", limit: int | None = None, per_condition: int | None = None
) -> list[dict]:
    """Jobs of ``suite.parquet`` (docs/contracts.md, section "The job") in file order: the ``aligned`` or
    ``inconsistent`` group or ``all``; with ``per_condition`` only the first that many jobs of each
    condition (a stratified sample that keeps every condition); then the first ``limit`` of them."""
    import pyarrow.parquet as pq

    if suite not in SUITES:
        raise ValueError(f"unknown suite {suite!r} (choose from {', '.join(SUITES)})")
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no suite file at {path}")
    rows = pq.read_table(path).to_pylist()
    required = ("job_id", "group", "start_x", "start_z", "goal_x", "goal_z", "physical_boxes", "map_boxes")
    for r in rows:
        missing = [c for c in required if c not in r]
        if missing:
            raise ValueError(f"{path}: job rows lack {missing}")
    if suite != "all":
        rows = [r for r in rows if r["group"] == suite]
    ids = [r["job_id"] for r in rows]
    if len(set(ids)) != len(ids):
        raise ValueError(f"{path}: duplicate job ids")
    if per_condition is not None:
        if per_condition < 1:
            raise ValueError("per_condition must be >= 1")
        taken: dict[tuple, int] = {}
        picked = []
        for r in rows:  # a condition = the condition columns of docs/contracts.md, "The job"
            c = tuple(r.get(k) for k in ("group", "aligned_variant", "geometry", "deformable", "noise"))
            if taken.get(c, 0) < per_condition:
                taken[c] = taken.get(c, 0) + 1
                picked.append(r)
        rows = picked
    return rows[:limit] if limit is not None else rows


def dataset_suite_path(dataset: str | Path) -> Path:
    return Path(dataset) / "suite.parquet"


# ------------------------------------------------------------------------------------------- rollout


@dataclass
class Rollout:
    """One finished (job, seed): the row of rollouts.parquet."""

    job_id: str
    seed: int
    positions: list[list[float]]
    success: bool
    collided: list[bool] = field(default_factory=list)
    clipped: list[bool] = field(default_factory=list)
    policy_ms: list[float] = field(default_factory=list)
    sim_ms: list[float] = field(default_factory=list)

    @property
    def blocks(self) -> int:
        return len(self.positions) - 1

    def row(self) -> dict[str, Any]:
        return {
            "job_id": self.job_id,
            "seed": int(self.seed),
            "positions": [[float(x), float(z)] for x, z in self.positions],
            "success": bool(self.success),
            "blocks": self.blocks,
            "collided": [bool(c) for c in self.collided],
            "clipped": [bool(c) for c in self.clipped],
            "collisions": int(sum(bool(c) for c in self.collided)),
            "policy_ms": [float(t) for t in self.policy_ms],
            "sim_ms": [float(t) for t in self.sim_ms],
        }


def _rollouts_schema():
    import pyarrow as pa

    return pa.schema(
        [
            ("job_id", pa.string()),
            ("seed", pa.int64()),
            ("positions", pa.list_(pa.list_(pa.float64()))),
            ("success", pa.bool_()),
            ("blocks", pa.int64()),
            ("collided", pa.list_(pa.bool_())),
            ("clipped", pa.list_(pa.bool_())),
            ("collisions", pa.int64()),
            ("policy_ms", pa.list_(pa.float64())),
            ("sim_ms", pa.list_(pa.float64())),
        ],
        metadata={"format": FORMAT},
    )


ROW_KEYS = (
    "job_id",
    "seed",
    "positions",
    "success",
    "blocks",
    "collided",
    "clipped",
    "collisions",
    "policy_ms",
    "sim_ms",
)


def _validate_row(row: Any) -> dict:
    if not isinstance(row, dict) or set(row) != set(ROW_KEYS):
        raise ValueError("malformed rollout row")
    if not isinstance(row["job_id"], str) or not isinstance(row["seed"], int):
        raise ValueError("malformed rollout row")
    pos = row["positions"]
    if not pos or any(len(p) != 2 for p in pos) or len(row["collided"]) != len(pos) - 1:
        raise ValueError("malformed rollout positions")
    return row


def write_rollouts(path: Path, rows: Sequence[dict]) -> None:
    """rollouts.parquet, atomically (write to a temporary file, then rename)."""
    import io

    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.Table.from_pylist(list(rows), schema=_rollouts_schema())
    buf = io.BytesIO()
    pq.write_table(table, buf, compression="zstd", compression_level=3)
    write_atomic(path, buf.getvalue())


def read_rollouts(path: Path) -> list[dict]:
    import pyarrow.parquet as pq

    table = pq.read_table(path)
    if set(table.column_names) != set(ROW_KEYS):
        raise ValueError(f"{path}: unexpected columns {table.column_names}")
    return [_validate_row(r) for r in table.to_pylist()]


def _read_sidecar(path: Path) -> list[dict]:
    rows = []
    if not path.exists():
        return rows
    with open(path, encoding="utf-8") as f:
        for line in f:
            if not line.endswith("\n"):
                break  # a line cut short by an interruption: that rollout is redone
            try:
                rows.append(_validate_row(json.loads(line)))
            except (ValueError, json.JSONDecodeError):
                break
    return rows


# ----------------------------------------------------------------------------------------- the loop


def _default_env_factory():
    from goinav_sim.env import GoinavEnv

    return GoinavEnv()


@dataclass
class _Slot:
    env: Any
    key: EpisodeKey | None = None
    job: Mapping | None = None
    obs: Any = None
    info: Any = None
    rollout: Rollout | None = None
    frames: list | None = None
    priors: list | None = None
    actions: list | None = None


def _recorder_frames(slot: _Slot) -> None:
    if slot.frames is not None:
        slot.frames.append(np.asarray(slot.obs["rgb"]))
        slot.priors.append(np.asarray(slot.obs["prior"], dtype=np.float32))


def _write_recording(out_dir: Path, slot: _Slot, policy_desc: Mapping) -> None:
    from goinav_data.mcap_io import FORMAT_VERSION, EpisodeData, display_prior, encode_episode
    from goinav_sim.prior import build_prior

    ro = slot.rollout
    job = dict(slot.job)
    ep = EpisodeData(
        meta={
            "job_id": ro.job_id,
            "seed": str(ro.seed),
            "job": job,
            "policy": dict(policy_desc),
            "source": "goinav eval",
            "format_version": FORMAT_VERSION,
        },
        rgb=np.stack(slot.frames).astype(np.uint8),
        goal_rgb=np.asarray(slot.obs["goal_rgb"], dtype=np.uint8),
        positions=np.asarray(ro.positions, dtype=np.float64),
        actions=np.asarray(slot.actions, dtype=np.float64).reshape(-1, 2),
        collided=np.asarray(ro.collided, dtype=bool),
        clipped=np.asarray(ro.clipped, dtype=bool),
        local_priors={"map": np.stack(slot.priors).astype(np.float32)},
        static_prior=display_prior(build_prior(job["map_boxes"])),
    )
    d = out_dir / "episodes"
    d.mkdir(exist_ok=True)
    write_atomic(d / f"{ro.job_id}__seed{ro.seed}.mcap", encode_episode(ep))


def run_episodes(
    pairs: Sequence[tuple[Mapping, int]],
    policy: Policy,
    *,
    env_factory: Callable[[], Any] | None = None,
    batch_envs: int = 1,
    on_done: Callable[[Rollout], None] | None = None,
    meter: Any = None,
    clock: Callable[[], float] = time.perf_counter,
    record_dir: Path | None = None,
) -> list[Rollout]:
    """Play (job, seed) pairs with ``batch_envs`` simulators in lockstep; one policy call per block
    for all running episodes. ``meter`` (:class:`eval.costs.CostMeter`): its first call is
    instrumented (FLOPs per action = the call's FLOPs over its environments; memory of the whole
    call), the others timed (only with ``batch_envs == 1``, the paper's setting)."""
    env_factory = env_factory or _default_env_factory
    pending = list(pairs)[::-1]
    slots = [_Slot(env=env_factory()) for _ in range(max(1, min(batch_envs, len(pending))))]
    done: list[Rollout] = []
    desc = policy.describe()

    def start(slot: _Slot) -> bool:
        if not pending:
            slot.key = None
            return False
        job, seed = pending.pop()
        obs, info = slot.env.reset(seed=int(seed), options={"job": dict(job)})
        slot.key, slot.job, slot.obs, slot.info = (str(job["job_id"]), int(seed)), job, obs, info
        slot.rollout = Rollout(
            job_id=slot.key[0], seed=slot.key[1], positions=[list(_xz(info))], success=False
        )
        if record_dir is not None:
            slot.frames, slot.priors, slot.actions = [], [], []
            _recorder_frames(slot)
        policy.begin(slot.key, job, obs, info)
        return True

    for s in slots:
        start(s)
    while any(s.key is not None for s in slots):
        active = [s for s in slots if s.key is not None]
        keys = [s.key for s in active]

        def decide(active=active, keys=keys):
            return np.asarray(
                policy.act(keys, [s.obs for s in active], [s.info for s in active]), dtype=np.float64
            )

        t0 = clock()
        if meter is not None and not meter.instrumented:
            actions = meter.instrument(decide, actions=len(active))
            policy_ms = (clock() - t0) * 1e3
        else:
            actions = decide()
            policy_ms = (clock() - t0) * 1e3
            if meter is not None and len(slots) == 1:
                meter.latencies_ms.append(policy_ms)
        for s, a in zip(active, actions, strict=True):
            t1 = clock()
            obs, _, terminated, truncated, info = s.env.step(a.astype(np.float32))
            sim_ms = (clock() - t1) * 1e3
            ro = s.rollout
            s.obs, s.info = obs, info
            ro.positions.append(list(_xz(info)))
            ro.collided.append(bool(info.get("collided", False)))
            ro.clipped.append(bool(info.get("clipped", False)))
            ro.policy_ms.append(policy_ms)
            ro.sim_ms.append(sim_ms)
            if s.actions is not None:
                s.actions.append(np.asarray(a, dtype=np.float64))
                _recorder_frames(s)
            max_blocks = int(s.job.get("max_blocks", C.MAX_BLOCKS))
            if terminated or truncated or ro.blocks >= max_blocks:
                ro.success = bool(terminated)
                policy.end(s.key)
                if record_dir is not None:
                    _write_recording(record_dir, s, desc)
                done.append(ro)
                if on_done is not None:
                    on_done(ro)
                start(s)
    for s in slots:
        close = getattr(s.env, "close", None)
        if close is not None:
            close()
    return done


# Worker processes (workers > 1): each builds its simulator and policy once.
_W: dict[str, Any] = {}


def _worker_init(policy_factory, env_factory, record_dir):
    _W["policy"] = policy_factory()
    _W["env"] = (env_factory or _default_env_factory)()
    _W["record_dir"] = record_dir


def _worker_run(job: Mapping, seed: int) -> dict:
    env = _W["env"]
    ro = run_episodes(
        [(job, seed)], _W["policy"], env_factory=lambda: _NoClose(env), record_dir=_W["record_dir"]
    )
    return ro[0].row()


class _NoClose:
    """The worker's one simulator, shared by its rollouts (``run_episodes`` closes its envs)."""

    def __init__(self, env):
        self._env = env

    def __getattr__(self, name):
        if name == "close":
            return None
        return getattr(self._env, name)


# -------------------------------------------------------------------------------------------- evaluate


@dataclass
class RunResult:
    out_dir: Path
    rows: list[dict]
    skipped: int
    ran: int
    run: dict

    @property
    def sr(self) -> float:
        return 100.0 * sum(r["success"] for r in self.rows) / max(1, len(self.rows))


def _progress(total: int, done: int, successes: int, enabled: bool):
    if not enabled:
        return None
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    prog = Progress(
        TextColumn("[bold]eval"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[sr]}"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        transient=False,
    )
    task = prog.add_task("eval", total=total, completed=done, sr=_sr_text(successes, done))
    return prog, task


def _sr_text(successes: int, n: int) -> str:
    return f"SR {100.0 * successes / n:5.1f}% ({successes}/{n})" if n else "SR   -  "


def evaluate(
    jobs: Sequence[Mapping] | str | Path,
    seeds: Sequence[int],
    policy_factory: Callable[[], Policy] | None = None,
    out_dir: str | Path = "results/run",
    *,
    policy: Policy | None = None,
    name: str | None = None,
    suite_path: str | Path | None = None,
    dataset: str | Path | None = None,
    suite: str = "all",
    limit: int | None = None,
    per_condition: int | None = None,
    resume: bool = False,
    record: bool = False,
    workers: int = 1,
    batch_envs: int = 1,
    env_factory: Callable[[], Any] | None = None,
    meta: Mapping | None = None,
    params_loaded: int | None = None,
    model_evals_per_action: int | None = None,
    device: Any = None,
    clock: Callable[[], float] = time.perf_counter,
    progress: bool = True,
) -> RunResult:
    """Play every (job, seed) and write ``run.json`` and ``rollouts.parquet`` (module docstring).

    ``jobs``: job dicts, or the path of a ``suite.parquet`` (then ``suite`` picks the group). Pass
    the policy either as ``policy_factory`` (needed for ``workers`` > 1; must be picklable then) or
    as ``policy``. ``limit``, ``per_condition``: see :func:`load_suite`. ``meta``: free fields for run.json
    (model, checkpoint, ...). ``params_loaded`` and ``model_evals_per_action`` go into ``costs``
    (a planner policy fills them itself). ``clock`` is injectable so tests get exact timings.
    """
    from eval.costs import CostMeter, count_params

    out_dir = Path(out_dir)
    if isinstance(jobs, str | Path):
        suite_path = Path(jobs)
        jobs = load_suite(suite_path, suite, limit, per_condition)
    else:
        if per_condition is not None:
            raise ValueError("per_condition needs the suite.parquet path as jobs")
        jobs = [dict(j) for j in jobs][:limit] if limit is not None else [dict(j) for j in jobs]
    if suite_path is None and dataset is not None:
        suite_path = dataset_suite_path(dataset)
    seeds = [int(s) for s in seeds]
    if not seeds or len(set(seeds)) != len(seeds):
        raise ValueError("seeds must be a non-empty list of distinct integers")
    if (policy is None) == (policy_factory is None):
        raise ValueError("pass exactly one of policy and policy_factory")
    if workers > 1 and policy_factory is None:
        raise ValueError("workers > 1 needs a picklable policy_factory")
    pol = policy if policy is not None else policy_factory()
    desc = pol.describe()

    run: dict[str, Any] = {"format": FORMAT, "name": name or out_dir.name}
    # `suite` and `dataset` are path strings the scorer follows (eval.score.resolve_suite_path).
    if suite_path is not None:
        run["suite"] = str(suite_path)
        run["suite_sha256"] = sha256_file(suite_path)
    else:
        run["suite_sha256"] = None
    if dataset is not None:
        run["dataset"] = str(dataset)
    run.update(
        {
            "suite_group": suite,
            "limit": limit,
            "per_condition": per_condition,
            "seeds": seeds,
            "policy": desc.get("policy", getattr(pol, "name", "policy")),
            "model": None,
            "checkpoint": None,
            "planner": desc.get("planner"),
        }
    )
    run.update({k: v for k, v in desc.items() if k not in ("policy", "planner")})
    run.update(dict(meta or {}))
    from eval.costs import runtime_info

    # not part of the resume identity: a run may resume with another batch or thread count
    run["runtime"] = runtime_info(batch_envs=int(batch_envs), workers=int(workers), device=device)
    identity = ("suite_sha256", "seeds", "policy", "planner", "model", "checkpoint")  # selection may widen

    out_dir.mkdir(parents=True, exist_ok=True)
    run_path, ro_path, side_path = out_dir / "run.json", out_dir / "rollouts.parquet", out_dir / SIDE_CAR
    previous: dict = {}
    if run_path.exists() or side_path.exists():
        if not resume:
            raise FileExistsError(
                f"{out_dir} already holds a run; pass resume=True (--resume) or another --out"
            )
        if run_path.exists():
            previous = json.loads(run_path.read_text())
            for k in identity:
                if previous.get(k) != run.get(k):
                    raise ValueError(
                        f"cannot resume {out_dir}: {k} differs ({previous.get(k)!r} vs {run.get(k)!r})"
                    )
    rows_by_key: dict[EpisodeKey, dict] = {}
    if resume:
        if ro_path.exists():
            for r in read_rollouts(ro_path):
                rows_by_key[(r["job_id"], r["seed"])] = r
        for r in _read_sidecar(side_path):
            rows_by_key[(r["job_id"], r["seed"])] = r
    # Write run.json first (with no costs yet) so an interrupted run can be resumed consistently.
    if not run_path.exists():
        write_atomic(
            run_path, (json.dumps({**run, "costs": None, "summary": None}, indent=2) + "\n").encode()
        )

    order = {(str(j["job_id"]), s): (ji, si) for ji, j in enumerate(jobs) for si, s in enumerate(seeds)}
    outside = [k for k in rows_by_key if k not in order]
    if outside:
        raise ValueError(
            f"cannot resume {out_dir}: {len(outside)} finished rollouts (e.g. {outside[0][0]} seed "
            f"{outside[0][1]}) lie outside the selection; resume with the same or a wider "
            "--suite/--limit/--per-condition"
        )
    todo = [(j, s) for s in seeds for j in jobs if (str(j["job_id"]), s) not in rows_by_key]
    skipped = len(order) - len(todo)
    succ = sum(bool(r["success"]) for r in rows_by_key.values())  # every finished row is in order (above)

    record_dir = out_dir if record else None
    meter = CostMeter(device=device)
    if params_loaded is not None:
        meter.params_loaded = params_loaded
    elif hasattr(getattr(pol, "model", None), "modules"):
        meter.params_loaded = count_params(pol.model.modules())
    if model_evals_per_action is not None:
        meter.model_evals_per_action = model_evals_per_action
    elif getattr(pol, "cfg", None) is not None:
        meter.model_evals_per_action = pol.cfg.model_evals_per_action

    prog = _progress(len(order), len(rows_by_key), succ, progress and todo != [])
    state = {"n": len(rows_by_key), "succ": succ}
    with open(side_path, "a", encoding="utf-8") as side:

        def on_done(row: dict) -> None:
            side.write(json.dumps(row) + "\n")
            side.flush()
            os.fsync(side.fileno())
            rows_by_key[(row["job_id"], row["seed"])] = row
            state["n"] += 1
            state["succ"] += bool(row["success"])
            if prog is not None:
                prog[0].update(prog[1], advance=1, sr=_sr_text(state["succ"], state["n"]))

        ctx = prog[0] if prog is not None else contextlib.nullcontext()
        with ctx:
            if workers <= 1:
                run_episodes(
                    todo,
                    pol,
                    env_factory=env_factory,
                    batch_envs=batch_envs,
                    on_done=lambda ro: on_done(ro.row()),
                    meter=meter,
                    clock=clock,
                    record_dir=record_dir,
                )
            else:
                _run_parallel(todo, policy_factory, env_factory, workers, record_dir, on_done)

    rows = sorted(rows_by_key.values(), key=lambda r: order[(r["job_id"], r["seed"])])
    write_rollouts(ro_path, rows)
    costs = meter.summary() if todo and workers <= 1 else (previous.get("costs") or meter.summary())
    if workers > 1 or batch_envs > 1:
        costs["note"] = "latency needs workers=1 and batch_envs=1 (the paper's environment batch of 1)"
    per_seed = {
        str(s): 100.0
        * sum(r["success"] for r in rows if r["seed"] == s)
        / max(1, sum(r["seed"] == s for r in rows))
        for s in seeds
    }
    run["costs"] = costs
    run["summary"] = {
        "rollouts": len(rows),
        "expected": len(order),
        "successes": int(sum(r["success"] for r in rows)),
        "sr_reported_by_simulator": per_seed,
        "collisions": int(sum(r["collisions"] for r in rows)),
    }
    write_atomic(run_path, (json.dumps(run, indent=2) + "\n").encode())
    side_path.unlink(missing_ok=True)
    return RunResult(out_dir=out_dir, rows=rows, skipped=skipped, ran=len(todo), run=run)


def _run_parallel(todo, policy_factory, env_factory, workers, record_dir, on_done) -> None:
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    ctx = mp.get_context("spawn")  # SAPIEN and torch do not survive fork
    with ProcessPoolExecutor(
        max_workers=workers,
        mp_context=ctx,
        initializer=_worker_init,
        initargs=(policy_factory, env_factory, record_dir),
    ) as ex:
        futures = [ex.submit(_worker_run, job, seed) for job, seed in todo]
        for fut in as_completed(futures):
            on_done(_validate_row(fut.result()))


def evaluate_model(
    wm: Any,
    cfg: Any,
    jobs: Sequence[Mapping] | str | Path,
    seeds: Sequence[int],
    out_dir: str | Path,
    *,
    checkpoint: str | Path | None = None,
    model_name: str | None = None,
    naive: bool = False,
    **kwargs: Any,
) -> RunResult:
    """Evaluate a loaded ``geomamba`` world model (GeoMambaWM or DinoWM) with the CEM planner ``cfg``
    (:class:`eval.cem.CEMConfig`); ``kwargs`` go to :func:`evaluate`. The model path of
    ``goinav eval``: whoever loads a checkpoint hands the model here."""
    from eval.costs import count_params
    from eval.wm_adapter import WorldModelPlanning

    model = WorldModelPlanning(wm)
    mcfg = getattr(wm, "cfg", None)
    meta = {
        "model": model_name or (getattr(mcfg, "model", None) or type(wm).__name__),
        "checkpoint": str(checkpoint) if checkpoint is not None else None,
        "model_config": mcfg.to_dict() if hasattr(mcfg, "to_dict") else None,
        **dict(kwargs.pop("meta", None) or {}),
    }
    return evaluate(
        jobs,
        seeds,
        policy=PlannerPolicy(model, cfg, naive=naive),
        out_dir=out_dir,
        meta=meta,
        params_loaded=count_params([wm]),
        model_evals_per_action=cfg.model_evals_per_action,
        device=model.device,
        **kwargs,
    )

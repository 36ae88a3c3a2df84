"""The rollout runner: (job, seed) pairs played in ``goinav_sim`` by a policy, its worker pool, and
what a resumed run keeps.

A rollout starts with ``env.reset(seed=seed, options={"job": job})`` and executes one action block per
policy decision until the simulator reports success (``terminated``: evaluation ends at the first
successful block) or ``max_blocks`` (``truncated``). ``batch_envs`` simulators run in lockstep with
one policy call per block for all of them; ``workers`` processes each own one simulator and policy.
With ``record``, each rollout is also written as MCAP (``goinav_data.mcap_io``) for Foxglove.

Resume: a run directory holds ``run.json`` (written first) and the side-car of finished rows; a
resumed run must agree on :data:`RESUME_IDENTITY` and keep every finished rollout in its selection
(docs/evaluation.md, section "Closed-loop evaluation").
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from eval.policies import EpisodeKey, Policy, xz
from eval.rollouts import SIDE_CAR, Rollout, read_rollouts, read_sidecar, validate_row
from goinav_sim import constants as C
from goinav_sim.files import write_atomic

# ----------------------------------------------------------------------------------------- the loop


def _default_env_factory():
    from goinav_sim.env import GoinavEnv

    return GoinavEnv()


def scene_env_factory(scene_version: int) -> Callable[[], Any]:
    """A picklable factory of GoinavEnvs rendering scene ``scene_version`` (docs/scene.md)."""
    import functools

    from goinav_sim.env import GoinavEnv

    return functools.partial(GoinavEnv, scene_version=int(scene_version))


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


def _start(slot: _Slot, pending: list, policy: Policy, record_dir: Path | None) -> None:
    """Reset ``slot`` to the next pending (job, seed), or mark it idle when none is left."""
    if not pending:
        slot.key = None
        return
    job, seed = pending.pop()
    obs, info = slot.env.reset(seed=int(seed), options={"job": dict(job)})
    slot.key, slot.job, slot.obs, slot.info = (str(job["job_id"]), int(seed)), job, obs, info
    slot.rollout = Rollout(job_id=slot.key[0], seed=slot.key[1], positions=[list(xz(info))], success=False)
    if record_dir is not None:
        slot.frames, slot.priors, slot.actions = [], [], []
        _recorder_frames(slot)
    policy.begin(slot.key, job, obs, info)


def _decide(
    policy: Policy, active: list[_Slot], meter: Any, clock: Callable[[], float], timed: bool
) -> tuple[np.ndarray, float]:
    """One policy call for every running episode: (actions (B, 2), its milliseconds). The meter's
    first call is instrumented; later ones are timed only when ``timed`` (one environment)."""
    keys = [s.key for s in active]

    def decide():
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
        if meter is not None and timed:
            meter.latencies_ms.append(policy_ms)
    return actions, policy_ms


def _advance(slot: _Slot, action: np.ndarray, policy_ms: float, clock: Callable[[], float]) -> bool:
    """Execute one block in ``slot``'s simulator and log it; True when the episode is over."""
    t1 = clock()
    obs, _, terminated, truncated, info = slot.env.step(action.astype(np.float32))
    sim_ms = (clock() - t1) * 1e3
    ro = slot.rollout
    slot.obs, slot.info = obs, info
    ro.positions.append(list(xz(info)))
    ro.collided.append(bool(info.get("collided", False)))
    ro.clipped.append(bool(info.get("clipped", False)))
    ro.policy_ms.append(policy_ms)
    ro.sim_ms.append(sim_ms)
    if slot.actions is not None:
        slot.actions.append(np.asarray(action, dtype=np.float64))
        _recorder_frames(slot)
    if terminated or truncated or ro.blocks >= int(slot.job.get("max_blocks", C.MAX_BLOCKS)):
        ro.success = bool(terminated)
        return True
    return False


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
    for s in slots:
        _start(s, pending, policy, record_dir)
    while any(s.key is not None for s in slots):
        active = [s for s in slots if s.key is not None]
        actions, policy_ms = _decide(policy, active, meter, clock, timed=len(slots) == 1)
        for s, a in zip(active, actions, strict=True):
            if not _advance(s, a, policy_ms, clock):
                continue
            policy.end(s.key)
            if record_dir is not None:
                _write_recording(record_dir, s, desc)
            done.append(s.rollout)
            if on_done is not None:
                on_done(s.rollout)
            _start(s, pending, policy, record_dir)
    for s in slots:
        close = getattr(s.env, "close", None)
        if close is not None:
            close()
    return done


# ----------------------------------------------------------------------------------- worker processes

# workers > 1: each process builds its simulator and policy once.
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


def run_parallel(
    todo: Sequence[tuple[Mapping, int]],
    policy_factory: Callable[[], Policy],
    env_factory: Callable[[], Any] | None,
    workers: int,
    record_dir: Path | None,
    on_done: Callable[[dict], None],
) -> None:
    """Play ``todo`` in ``workers`` spawned processes; ``on_done`` gets each validated row as it ends."""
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
            on_done(validate_row(fut.result()))


# ---------------------------------------------------------------------------------------------- resume

RESUME_IDENTITY = (
    "suite_sha256", "seeds", "policy", "planner", "model", "checkpoint", "checkpoint_file", "planner_name",
    "scene_version",
)  # fmt: skip
"""run.json fields a resumed run must share with the run it continues (its selection may widen)."""
# compared only when the earlier run.json has them (older runs lack them)
_LATER_IDENTITY = ("planner_name", "checkpoint_file")
# Runs made before scene versions all rendered scene 1; a run whose environments come from a caller's
# factory (tests, tools) records no scene and is not compared on it.
_ABSENT_MEANS = {"scene_version": 1}


def load_finished(out_dir: Path, run: Mapping, resume: bool) -> tuple[dict, dict[EpisodeKey, dict]]:
    """(the earlier run.json or {}, its finished rows by (job_id, seed)) of ``out_dir``. Refuses a
    run directory already in use unless ``resume``, and a resume that changes the identity."""
    run_path, ro_path, side_path = out_dir / "run.json", out_dir / "rollouts.parquet", out_dir / SIDE_CAR
    previous: dict = {}
    if run_path.exists() or side_path.exists():
        if not resume:
            raise FileExistsError(
                f"{out_dir} already holds a run; pass resume=True (--resume) or another --out"
            )
        if run_path.exists():
            previous = json.loads(run_path.read_text())
            for k in RESUME_IDENTITY:
                if (k in _LATER_IDENTITY and k not in previous) or (k in _ABSENT_MEANS and k not in run):
                    continue
                before = previous.get(k, _ABSENT_MEANS.get(k))
                if before != run.get(k):
                    hint = (
                        "; to add seeds, play them into another --out under the same --name "
                        "(goinav score merges the parts)"
                        if k == "seeds"
                        else ""
                    )
                    raise ValueError(
                        f"cannot resume {out_dir}: {k} differs ({before!r} vs {run.get(k)!r}){hint}"
                    )
    rows_by_key: dict[EpisodeKey, dict] = {}
    if resume:
        if ro_path.exists():
            for r in read_rollouts(ro_path):
                rows_by_key[(r["job_id"], r["seed"])] = r
        for r in read_sidecar(side_path):
            rows_by_key[(r["job_id"], r["seed"])] = r
    return previous, rows_by_key


def check_selection(out_dir: Path, done: Mapping[EpisodeKey, dict], order: Mapping[EpisodeKey, Any]) -> None:
    """A resume may widen the selection, never narrow it: finished rollouts outside it are refused."""
    outside = [k for k in done if k not in order]
    if outside:
        raise ValueError(
            f"cannot resume {out_dir}: {len(outside)} finished rollouts (e.g. {outside[0][0]} seed "
            f"{outside[0][1]}) lie outside the selection; resume with the same or a wider "
            "--group/--limit/--per-condition"
        )

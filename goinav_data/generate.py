"""``goinav generate``: simulate a recipe's physical episodes and write a dataset root (issue 3, A.1.5).

One physical episode is one unit of work (:func:`run_episode_task`, the same function on every executor):
simulate the noise-free physical job with its behaviour policy, record the clean frames, poses, actions
and the local prior query of every map variant its views need, encode the MCAP file (``mcap_io``) and
write it atomically (temporary file in the same directory, then ``os.replace``). A kill therefore
leaves only whole episodes (and perhaps a stray temporary file, removed on ``--resume``).

After the episodes, the parent builds every index from the episode files themselves (so a resumed run
and a fresh one index identical bytes), then the suite, the manifest and the card. Nothing written
depends on time, host, worker count or completion order, so ``dataset_sha256`` is a function of the
recipe and the code alone.

Executors: ``local`` (this process for 1 worker, else a spawn-based process pool) and ``ray``
(optional extra ``goinav[ray]``; ``ray.init()`` joins ``RAY_ADDRESS`` or starts a local instance).
"""

from __future__ import annotations

import functools
import json
import os
import time
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from goinav_data.episodes import EpisodeSpec, episode_specs
from goinav_data.manifest import STATE_FILE, generator_version, git_commit, write_manifest_and_card
from goinav_data.mcap_io import FORMAT_VERSION, EpisodeData, display_prior, encode_episode
from goinav_data.recipe import FormatSpec, Recipe
from goinav_sim.files import sha256_bytes, write_atomic


class GenerateError(RuntimeError):
    """A generation that cannot start or continue (the message is one line for the user)."""


# ------------------------------------------------------------------------------------- the task


_ENVS: dict[int, Any] = {}


def _env(scene_version: int) -> Any:
    """One GoinavEnv per process and scene version: its renderer is expensive to start (docs/facts.md)
    and reusable."""
    if scene_version not in _ENVS:
        from goinav_sim.env import GoinavEnv

        _ENVS[scene_version] = GoinavEnv(scene_version=scene_version)
    return _ENVS[scene_version]


def simulate_episode(spec: EpisodeSpec) -> EpisodeData:
    """Run one physical episode (clean RGB: corruptions are applied at load time from the view's seed)."""
    from goinav_sim.jobs import make_job
    from goinav_sim.policies import make_policy

    job = make_job(spec.layout_id, spec.job_condition)
    if job["noise"] is not None:
        raise GenerateError(f"{spec.episode_id}: physical jobs must be noise-free")
    env = _env(spec.scene_version)
    obs, info = env.reset(seed=spec.seed, options={"job": job})
    policy = make_policy(spec.policy, job, spec.seed)
    frames, priors, positions = [obs["rgb"]], [obs["prior"]], [info["position"]]
    actions, collided, clipped = [], [], []
    terminated = truncated = False
    while not (terminated or truncated) and len(actions) < spec.max_blocks:
        a = np.asarray(policy.act(info["position"], info["block"]), dtype=np.float64)
        if policy.done:  # the policy has nothing more to do (its act returned no motion)
            break
        obs, _, terminated, truncated, info = env.step(a)
        actions.append(a)
        collided.append(info["collided"])
        clipped.append(info["clipped"])
        frames.append(obs["rgb"])
        priors.append(obs["prior"])
        positions.append(info["position"])
    return assemble_episode(
        spec,
        job,
        frames=frames,
        goal_rgb=obs["goal_rgb"],
        positions=positions,
        actions=actions,
        collided=collided,
        clipped=clipped,
        base_priors=priors,
        outcome={
            "terminated": bool(terminated),
            "truncated": bool(truncated),
            "policy_done": bool(policy.done),
        },
    )


@functools.lru_cache(maxsize=16)
def _display_prior(map_json: str) -> np.ndarray:
    from goinav_sim.prior import PriorQuery

    return display_prior(PriorQuery.from_boxes(json.loads(map_json)).points)


def assemble_episode(
    spec: EpisodeSpec,
    job: dict,
    frames: list,
    goal_rgb: np.ndarray,
    positions: list,
    actions: list,
    collided: list,
    clipped: list,
    base_priors: list | None,
    outcome: dict[str, bool],
) -> EpisodeData:
    """An :class:`EpisodeData` from a rollout: adds every map variant's local queries and the record.

    ``base_priors`` are the observed queries of the job's own map (None: compute them too).
    """
    from goinav_sim.condition import Condition
    from goinav_sim.jobs import make_job
    from goinav_sim.prior import PriorQuery

    pos = np.asarray(positions, dtype=np.float64).reshape(-1, 2)
    maps = {}
    local = {}
    if base_priors is not None:
        local[spec.base_variant] = np.stack(base_priors).astype(np.float32)
    for variant in spec.map_variants:
        vjob = make_job(spec.layout_id, Condition.parse(variant))
        maps[variant] = vjob["map_boxes"]
        if variant not in local:
            local[variant] = PriorQuery.from_boxes(vjob["map_boxes"]).query_many(pos)
    if maps[spec.base_variant] != job["map_boxes"]:
        raise GenerateError(f"{spec.episode_id}: base map variant {spec.base_variant} is not the job's map")
    meta = {
        "format_version": FORMAT_VERSION,
        "generator": generator_version(),
        "episode_id": spec.episode_id,
        "family": spec.family,
        "policy": spec.policy,
        "slot": spec.slot,
        "layout_id": spec.layout_id,
        "split": spec.split,
        "seed": spec.seed,
        "job_condition": spec.job_condition,
        "job": job,
        "maps": maps,
        "base_variant": spec.base_variant,
        "map_variants": list(spec.map_variants),
        "max_blocks": spec.max_blocks,
        "n_steps": len(actions),
        **outcome,
        "block_seconds": 0.4,
        "prior_columns": ["x", "y", "z", "walkable", "deformable"],
        "static_prior": "display subsample (first point per 0.1 m voxel) of goinav_sim.prior.build_prior(maps[base_variant])",
    }
    if spec.scene_version != 1:  # absent means scene 1, so goinav-v1 episodes keep their bytes
        meta["scene_version"] = spec.scene_version
    return EpisodeData(
        meta=meta,
        rgb=np.stack(frames).astype(np.uint8),
        goal_rgb=np.asarray(goal_rgb, dtype=np.uint8),
        positions=pos,
        actions=np.asarray(actions, dtype=np.float64).reshape(-1, 2),
        collided=np.asarray(collided, dtype=bool),
        clipped=np.asarray(clipped, dtype=bool),
        local_priors=local,
        static_prior=_display_prior(json.dumps(job["map_boxes"], sort_keys=True)),
    )


def run_episode_task(spec: dict, root: str, fmt: dict) -> dict:
    """The unit of work: simulate, encode and atomically write one episode; returns a small summary.

    Takes and returns plain dicts so the same function runs in-process, in a process pool and on Ray.
    """
    s = EpisodeSpec(**{**spec, "map_variants": tuple(spec["map_variants"])})
    path = Path(root) / s.file
    if path.exists():  # another attempt (Ray retry, a resumed run) already wrote it whole
        data = path.read_bytes()
    else:
        ep = simulate_episode(s)
        data = encode_episode(ep, **fmt)
        write_atomic(path, data)
    return {"episode_id": s.episode_id, "sha256": sha256_bytes(data), "bytes": len(data)}


def _worker_init() -> None:
    # Parallel workers each get one lavapipe thread: two workers on two cores, no oversubscription.
    os.environ.setdefault("LP_NUM_THREADS", "1")
    os.environ.setdefault("OMP_NUM_THREADS", "1")


# ------------------------------------------------------------------------------------ executors


def _run_local(tasks: list[dict], root: str, fmt: dict, workers: int, tick: Callable[[dict], None]) -> None:
    if workers <= 1:
        for t in tasks:
            tick(run_episode_task(t, root, fmt))
        return
    import multiprocessing as mp
    from concurrent.futures import FIRST_EXCEPTION, ProcessPoolExecutor, wait

    ctx = mp.get_context("spawn")  # never fork a process that may hold a Vulkan device
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_worker_init) as pool:
        pending = {pool.submit(run_episode_task, t, root, fmt) for t in tasks}
        try:
            while pending:
                done, pending = wait(pending, return_when=FIRST_EXCEPTION)
                for fut in done:
                    tick(fut.result())  # re-raises a worker's exception here
        except BaseException:
            # a full disk fails every episode after it: stop now instead of running them all
            pool.shutdown(wait=True, cancel_futures=True)
            raise


def _run_ray(tasks: list[dict], root: str, fmt: dict, workers: int, tick: Callable[[dict], None]) -> None:
    try:
        import ray
    except ImportError:
        raise GenerateError("the ray executor needs ray: pip install 'goinav[ray]'") from None
    started = False
    if not ray.is_initialized():
        kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
        if not os.environ.get("RAY_ADDRESS"):
            kwargs["num_cpus"] = max(1, workers)
        ray.init(**kwargs)
        started = True
    try:
        remote = ray.remote(num_cpus=1, max_retries=2)(run_episode_task)
        root_abs = str(Path(root).resolve())  # a Ray cluster's workers must see this path (shared FS)
        pending = [remote.remote(t, root_abs, fmt) for t in tasks]
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for ref in done:
                tick(ray.get(ref))
    finally:
        if started:
            ray.shutdown()


EXECUTORS = {"local": _run_local, "ray": _run_ray}


# ------------------------------------------------------------------------------------ the driver


@dataclass
class GenerateResult:
    root: Path
    episodes_total: int
    episodes_run: int
    seconds: float
    dataset_sha256: str


def _clean_temporaries(root: Path) -> None:
    for p in root.rglob(".*.tmp"):
        if p.is_file() and not p.is_symlink():
            p.unlink()


def _check_state(root: Path, recipe: Recipe, resume: bool, n_missing: Callable[[], int]) -> None:
    """Refuse to overwrite or mix; record this invocation (commit, episodes missing) in the state file.

    The simulator's code decides an episode's bytes, so each invocation's git commit is kept and the
    manifest lists them (``generation_runs``): a dataset whose runs differ was made by mixed code.
    """
    state = root / STATE_FILE
    runs: list = []
    if root.exists() and any(root.iterdir()):
        if not resume:
            raise GenerateError(f"{root} is not empty: pass --resume to continue it, or choose a new --out")
        if not state.is_file():
            raise GenerateError(
                f"{root} was not made by goinav generate (no {STATE_FILE}); refusing to resume"
            )
        try:
            old = json.loads(state.read_text())
        except (OSError, json.JSONDecodeError):
            raise GenerateError(f"{state}: unreadable generation state") from None
        if old.get("recipe_sha256") != recipe.sha256():
            raise GenerateError(
                f"{root} was generated from another recipe ({old.get('recipe')!r}); refusing to mix"
            )
        if old.get("format_version", "").split(".")[0] != FORMAT_VERSION.split(".")[0]:
            raise GenerateError(
                f"{root} holds format {old.get('format_version')!r}; this goinav writes {FORMAT_VERSION}"
            )
        runs = list(old.get("runs", []))
    root.mkdir(parents=True, exist_ok=True)
    runs.append(
        {"generator": generator_version(), "git_commit": git_commit(), "episodes_missing": n_missing()}
    )
    body = {
        "recipe": recipe.name,
        "recipe_sha256": recipe.sha256(),
        "format_version": FORMAT_VERSION,
        "runs": runs,
    }
    write_atomic(state, (json.dumps(body, sort_keys=True, indent=1) + "\n").encode())


def missing_episodes(root: Path, specs: Iterable[EpisodeSpec]) -> list[EpisodeSpec]:
    """The episodes whose final file does not exist yet (atomic writes: an existing file is whole)."""
    return [s for s in specs if not (root / s.file).is_file()]


def generate(
    recipe: Recipe,
    out: str | Path,
    workers: int = 1,
    resume: bool = False,
    executor: str = "local",
    progress: bool = True,
    limit: int | None = None,
) -> GenerateResult:
    """Generate (or, with ``resume``, complete) the dataset of ``recipe`` under ``out``.

    ``limit`` stops after that many new episodes without finishing the dataset (tests of interrupted
    runs); the indexes and manifest are only written once every episode exists.
    """
    if executor not in EXECUTORS:
        raise GenerateError(f"unknown executor {executor!r}; choose from {sorted(EXECUTORS)}")
    if workers < 1:
        raise GenerateError("--workers must be >= 1")
    root = Path(out)
    t0 = time.perf_counter()
    specs = episode_specs(recipe)
    _check_state(root, recipe, resume, lambda: len(missing_episodes(root, specs)))
    _clean_temporaries(root)
    todo = missing_episodes(root, specs)
    if limit is not None:
        todo = todo[:limit]
    fmt = asdict(recipe.format) if isinstance(recipe.format, FormatSpec) else dict(recipe.format)
    tasks = [{**asdict(s), "map_variants": list(s.map_variants)} for s in todo]
    _execute(
        tasks, str(root), fmt, workers, executor, progress, total=len(specs), done=len(specs) - len(todo)
    )
    dataset_sha = ""
    if not missing_episodes(root, specs):
        dataset_sha = write_manifest_and_card(root, recipe, specs)
    return GenerateResult(root, len(specs), len(todo), time.perf_counter() - t0, dataset_sha)


def _execute(tasks, root, fmt, workers, executor, progress, total, done) -> None:
    if not tasks:
        return
    if not progress:
        EXECUTORS[executor](tasks, root, fmt, workers, lambda r: None)
        return
    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    columns = (
        TextColumn("[bold]episodes"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[rate]} ep/s"),
        TimeElapsedColumn(),
        TextColumn("eta"),
        TimeRemainingColumn(),
    )
    start = time.perf_counter()
    with Progress(*columns, console=Console(stderr=True)) as bar:
        task = bar.add_task("generate", total=total, completed=done, rate="-")
        count = [0]

        def tick(_: dict) -> None:
            count[0] += 1
            rate = count[0] / max(time.perf_counter() - start, 1e-9)
            bar.update(task, advance=1, rate=f"{rate:.2f}")

        EXECUTORS[executor](tasks, root, fmt, workers, tick)

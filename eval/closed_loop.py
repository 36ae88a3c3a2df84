"""Closed-loop evaluation: every (job, seed) of a suite played in ``goinav_sim`` by a policy
(paper 3.6, 4, A.1.6, A.1.7, A.2.7), written as ``OUT/run.json`` and ``OUT/rollouts.parquet``.

- :func:`load_suite`: the jobs of a ``suite.parquet`` (a group, a stratified sample, a limit, a shard);
- :func:`source_jobs`: the jobs of a job source (the suite or a validation source) as a run plays them;
- :func:`evaluate`: any policy (:mod:`eval.policies`) through the runner (:mod:`eval.runner`), the
  rows in :mod:`eval.rollouts`' columns; run.json records what was played and by what (policy,
  model, checkpoint, ``planner`` settings and ``planner_name``), the costs and a summary;
- :func:`evaluate_model`: a loaded world model with a registered planner (:mod:`eval.planners`).

Resumable: each finished rollout goes to a side-car first; ``resume=True`` skips what is done and
merges by suite order (same bytes however often the run was cut); a resume may widen the
selection but never narrow it, nor change the suite, seeds, policy, planner or model.

The format: docs/contracts.md, section "Rollouts and results"; columns, resume rules and workers:
docs/evaluation.md, section "Closed-loop evaluation".
"""

from __future__ import annotations

import contextlib
import json
import os
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from eval.planners import DEFAULT_PLANNER
from eval.policies import EpisodeKey, PlannerPolicy, Policy
from eval.rollouts import FORMAT, JOB_FILES, SIDE_CAR, check_job_source, naming, write_rollouts
from eval.runner import check_selection, load_finished, run_episodes, run_parallel
from goinav_sim.files import sha256_file, write_atomic  # the suite hash the scorer checks, by the same code

# ------------------------------------------------------------------------------------------- suite


SUITES = ("aligned", "inconsistent", "all")


def load_suite(
    path: str | Path,
    suite: str = "all",
    limit: int | None = None,
    per_condition: int | None = None,
    shard: tuple[int, int] | None = None,
) -> list[dict]:
    """Jobs of ``suite.parquet`` (docs/contracts.md, section "The job") in file order: the ``aligned`` or
    ``inconsistent`` group or ``all``; with ``per_condition`` only the first that many jobs of each
    condition (a stratified sample that keeps every condition); then the first ``limit`` of them;
    then, with ``shard`` = (k, n), every n-th of those from the k-th on (:func:`take_shard`)."""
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
    return take_shard(rows[:limit] if limit is not None else rows, shard)


def check_shard(shard: Sequence[int] | None) -> tuple[int, int] | None:
    """``shard`` as a (k, n) pair with 1 <= k <= n, or None; a ValueError names a bad one."""
    if shard is None:
        return None
    k, n = (int(v) for v in shard)
    if not 1 <= k <= n:
        raise ValueError(f"shard {k}/{n}: expected K/N with 1 <= K <= N")
    return k, n


def take_shard(rows: list, shard: Sequence[int] | None) -> list:
    """Shard k of n of a job selection: the jobs at positions k-1, k-1+n, k-1+2n, ... Dealt round
    the selection, so each shard holds a mix of its conditions and costs about 1/n of the time; the n
    shards are disjoint and together are the selection (docs/evaluation.md, "Sharding a run")."""
    pair = check_shard(shard)
    return rows if pair is None else rows[pair[0] - 1 :: pair[1]]


def dataset_suite_path(dataset: str | Path) -> Path:
    return Path(dataset) / "suite.parquet"


def _validation_table(dataset: str | Path, jobs: str):
    """The jobs of the validation source ``jobs`` ("val" or "val-suite", a key of ``JOB_FILES``) as a
    suite table; the callers have checked the source."""
    from goinav_data.tables import validation_layout_suite, validation_suite

    return {"val": validation_suite, "val-suite": validation_layout_suite}[jobs](dataset)


def source_jobs(dataset: str | Path, source: str) -> list[dict]:
    """Every job of the job source ``source`` (``eval.rollouts.JOB_SOURCES``), as the rows
    ``goinav eval --jobs SOURCE`` plays: the dataset's suite.parquet (:func:`load_suite`, ``all``) or a
    validation source's table (the one :func:`validation_suite_file` writes), so that ``goinav
    diagnose --ranking-jobs SOURCE`` ranks at the same start states (docs/diagnostics.md). A bad
    source or dataset raises ValueError (``DatasetError`` is one); a missing suite FileNotFoundError."""
    if check_job_source(source) == "suite":
        return load_suite(dataset_suite_path(dataset), "all")
    return _validation_table(dataset, source).to_dicts()


def validation_suite_file(dataset: str | Path, out_dir: str | Path, jobs: str = "val") -> Path:
    """``OUT/val_jobs.parquet`` (``jobs="val"``: the dataset's validation jobs,
    ``goinav_data.tables.validation_suite``) or ``OUT/val_suite_jobs.parquet`` (``"val-suite"``: the
    suite's composition on the validation layouts, ``validation_layout_suite``) as a suite file, which
    run.json names as the run's suite so that ``goinav score`` and ``--resume`` check it like any
    suite (docs/evaluation.md, "Validation jobs"). Written atomically; an existing file is kept when it
    holds the same jobs, and a ValueError names one that differs (the run folder was played on another
    dataset), so nothing is overwritten."""
    import io

    from goinav_data.suite import write_parquet_atomic

    df = _validation_table(dataset, jobs)
    path = Path(out_dir) / JOB_FILES[jobs]
    if df.height == 0:
        raise ValueError(f"{dataset}: the dataset has no validation episodes (split 'val')")
    if path.is_file():
        buf = io.BytesIO()
        df.write_parquet(buf, compression="zstd", compression_level=3, statistics=True)
        if path.read_bytes() != buf.getvalue():
            raise ValueError(
                f"{path} holds other jobs than {dataset}'s validation episodes: "
                "this run folder was played on another dataset (choose another --out)"
            )
        return path
    path.parent.mkdir(parents=True, exist_ok=True)
    return write_parquet_atomic(df, path)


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


def _select_jobs(
    jobs: Sequence[Mapping] | str | Path,
    suite: str,
    limit: int | None,
    per_condition: int | None,
    shard: tuple[int, int] | None = None,
) -> tuple[list[dict], Path | None]:
    """(the jobs to play, the suite file they come from when ``jobs`` names one)."""
    if isinstance(jobs, str | Path):
        return load_suite(Path(jobs), suite, limit, per_condition, shard), Path(jobs)
    if per_condition is not None:
        raise ValueError("per_condition needs the suite.parquet path as jobs")
    rows = [dict(j) for j in jobs]
    return take_shard(rows[:limit] if limit is not None else rows, shard), None


def _run_header(
    out_dir: Path, name: str | None, suite_path: Path | None, dataset: str | Path | None,
    selection: Mapping[str, Any], pol: Policy, meta: Mapping | None, runtime: Mapping,
) -> dict[str, Any]:  # fmt: skip
    """run.json without costs and summary: what was played, by what (the resume identity)."""
    desc = pol.describe()
    run: dict[str, Any] = {"format": FORMAT, "name": name or out_dir.name}
    # `suite` and `dataset` are path strings the scorer follows (eval.score.resolve_suite_path):
    # absolute, so `goinav score` works from any folder, and the suite also relative to the run folder,
    # so a results tree moved together with its dataset still finds it (the sha256 decides).
    if suite_path is not None:
        suite_abs = Path(suite_path).resolve()
        run["suite"] = str(suite_abs)
        run["suite_from_run"] = os.path.relpath(suite_abs, out_dir.resolve())
        run["suite_sha256"] = sha256_file(suite_path)
    else:
        run["suite_sha256"] = None
    if dataset is not None:
        run["dataset"] = str(Path(dataset).resolve())
    run.update(selection)
    run.update(
        {
            "policy": desc.get("policy", getattr(pol, "name", "policy")),
            "model": None,
            "checkpoint": None,
            "planner": desc.get("planner"),
            "planner_name": desc.get("planner_name"),
        }
    )
    run.update({k: v for k, v in desc.items() if k not in ("policy", "planner")})
    run.update(dict(meta or {}))
    # not part of the resume identity: a run may resume with another batch or thread count
    run["runtime"] = dict(runtime)
    return run


def _make_meter(pol: Policy, device: Any, params_loaded: int | None, model_evals_per_action: int | None):
    """The run's :class:`eval.costs.CostMeter`; a planner policy states its own counts."""
    from eval.costs import CostMeter, count_params

    meter = CostMeter(device=device)
    if params_loaded is not None:
        meter.params_loaded = params_loaded
    elif hasattr(getattr(pol, "model", None), "modules"):
        meter.params_loaded = count_params(pol.model.modules())
    if model_evals_per_action is not None:
        meter.model_evals_per_action = model_evals_per_action
    elif getattr(pol, "model_evals_per_action", None) is not None:
        meter.model_evals_per_action = pol.model_evals_per_action
    return meter


def _drop_cut_line(side_path: Path) -> None:
    """Cut the side-car after its last complete line: a line cut short by a kill or a full disk would
    otherwise run into the next appended row and hide every row after it from a later resume."""
    if not side_path.exists():
        return
    data = side_path.read_bytes()
    keep = data.rfind(b"\n") + 1
    if keep < len(data):
        with open(side_path, "r+b") as f:
            f.truncate(keep)


def _play(
    todo: list, rows_by_key: dict[EpisodeKey, dict], total: int, side_path: Path, pol: Policy,
    policy_factory: Callable[[], Policy] | None, play: Mapping[str, Any], progress: bool,
) -> None:  # fmt: skip
    """Run ``todo``, appending each finished row to the side-car (flushed) and to ``rows_by_key``.
    ``play``: env_factory, batch_envs, workers, meter, clock, record_dir."""
    succ = sum(bool(r["success"]) for r in rows_by_key.values())  # every finished row is in the selection
    prog = _progress(total, len(rows_by_key), succ, progress and todo != [])
    state = {"n": len(rows_by_key), "succ": succ}
    _drop_cut_line(side_path)
    with open(side_path, "a", encoding="utf-8") as side:

        def on_done(row: dict) -> None:
            with naming(side_path):
                side.write(json.dumps(row) + "\n")
                side.flush()
                os.fsync(side.fileno())
            rows_by_key[(row["job_id"], row["seed"])] = row
            state["n"] += 1
            state["succ"] += bool(row["success"])
            if prog is not None:
                prog[0].update(prog[1], advance=1, sr=_sr_text(state["succ"], state["n"]))

        with prog[0] if prog is not None else contextlib.nullcontext():
            if play["workers"] <= 1:
                run_episodes(
                    todo,
                    pol,
                    env_factory=play["env_factory"],
                    batch_envs=play["batch_envs"],
                    on_done=lambda ro: on_done(ro.row()),
                    meter=play["meter"],
                    clock=play["clock"],
                    record_dir=play["record_dir"],
                )
            else:
                run_parallel(
                    todo, policy_factory, play["env_factory"], play["workers"], play["record_dir"], on_done
                )


def _summary(rows: list[dict], seeds: list[int], expected: int) -> dict[str, Any]:
    """run.json ``summary``: counts and the SR per seed as the simulator reported it."""
    per_seed = {
        str(s): 100.0
        * sum(r["success"] for r in rows if r["seed"] == s)
        / max(1, sum(r["seed"] == s for r in rows))
        for s in seeds
    }
    return {
        "rollouts": len(rows),
        "expected": expected,
        "successes": int(sum(r["success"] for r in rows)),
        "sr_reported_by_simulator": per_seed,
        "collisions": int(sum(r["collisions"] for r in rows)),
    }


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
    shard: tuple[int, int] | None = None,
    resume: bool = False,
    record: bool = False,
    workers: int = 1,
    batch_envs: int = 1,
    env_factory: Callable[[], Any] | None = None,
    scene_version: int | None = None,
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
    as ``policy``. ``limit``, ``per_condition``, ``shard``: see :func:`load_suite`. ``meta``: free fields for run.json
    (model, checkpoint, ...). ``params_loaded`` and ``model_evals_per_action`` go into ``costs``
    (a planner policy fills them itself). ``clock`` is injectable so tests get exact timings.
    ``scene_version``: the room the episodes are rendered in (default: the dataset's, see
    :func:`run_scene_version`); ignored when ``env_factory`` builds the environments.
    """
    from eval.costs import runtime_info
    from eval.runner import scene_env_factory

    out_dir = Path(out_dir)
    shard = check_shard(shard)
    jobs, from_file = _select_jobs(jobs, suite, limit, per_condition, shard)
    suite_path = from_file if from_file is not None else suite_path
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
    selection = {"suite_group": suite, "limit": limit, "per_condition": per_condition, "seeds": seeds}
    if shard is not None:  # absent when unsharded: run.json of unsharded runs keeps its bytes
        selection["shard"] = list(shard)
    runtime = runtime_info(batch_envs=int(batch_envs), workers=int(workers), device=device)
    run = _run_header(out_dir, name, suite_path, dataset, selection, pol, meta, runtime)
    if env_factory is None:
        run["scene_version"] = run_scene_version(scene_version, dataset, suite_path)
        env_factory = scene_env_factory(run["scene_version"])

    out_dir.mkdir(parents=True, exist_ok=True)
    run_path, ro_path, side_path = out_dir / "run.json", out_dir / "rollouts.parquet", out_dir / SIDE_CAR
    previous, rows_by_key = load_finished(out_dir, run, resume)
    # Write run.json first (with no costs yet) so an interrupted run can be resumed consistently.
    if not run_path.exists():
        _write_json(run_path, {**run, "costs": None, "summary": None})
    order = {(str(j["job_id"]), s): (ji, si) for ji, j in enumerate(jobs) for si, s in enumerate(seeds)}
    check_selection(out_dir, rows_by_key, order)
    todo = [(j, s) for s in seeds for j in jobs if (str(j["job_id"]), s) not in rows_by_key]
    skipped = len(order) - len(todo)

    meter = _make_meter(pol, device, params_loaded, model_evals_per_action)
    play = {"env_factory": env_factory, "batch_envs": batch_envs, "workers": workers, "meter": meter,
            "clock": clock, "record_dir": out_dir if record else None}  # fmt: skip
    _play(todo, rows_by_key, len(order), side_path, pol, policy_factory, play, progress)

    rows = sorted(rows_by_key.values(), key=lambda r: order[(r["job_id"], r["seed"])])
    write_rollouts(ro_path, rows)
    costs = meter.summary() if todo and workers <= 1 else (previous.get("costs") or meter.summary())
    if workers > 1 or batch_envs > 1:
        costs["note"] = "latency needs workers=1 and batch_envs=1 (the paper's environment batch of 1)"
    run["costs"] = costs
    run["summary"] = _summary(rows, seeds, len(order))
    _write_json(run_path, run)
    side_path.unlink(missing_ok=True)
    return RunResult(out_dir=out_dir, rows=rows, skipped=skipped, ran=len(todo), run=run)


def run_scene_version(scene_version: int | None, dataset: str | Path | None, suite_path: Path | None) -> int:
    """The scene an evaluation renders: ``scene_version`` when given, else the dataset's (its manifest,
    found from ``dataset`` or beside the suite file; a dataset without one is scene 1), else the
    latest scene (docs/scene.md). A model must be evaluated in the room it was trained in."""
    from goinav_data.manifest import MANIFEST, scene_version_of
    from goinav_sim.scene import LATEST_SCENE, check_scene_version

    if scene_version is not None:
        return check_scene_version(scene_version)
    for root in (dataset, None if suite_path is None else Path(suite_path).parent):
        if root is not None and (Path(root) / MANIFEST).is_file():
            return scene_version_of(json.loads((Path(root) / MANIFEST).read_text(encoding="utf-8")))
    return LATEST_SCENE


def _write_json(path: Path, obj: Mapping) -> None:
    with naming(path):
        write_atomic(path, (json.dumps(obj, indent=2) + "\n").encode())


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
    planner: str = DEFAULT_PLANNER,
    **kwargs: Any,
) -> RunResult:
    """Evaluate a loaded ``geomamba`` world model (GeoMambaWM or DinoWM) with the registered
    ``planner`` (:mod:`eval.planners`) configured by ``cfg`` (for CEM a :class:`eval.cem.CEMConfig`;
    a preset name, or None for the planner's default preset); ``kwargs`` go to :func:`evaluate`. The
    model path of ``goinav eval``: whoever loads a checkpoint hands the model here."""
    from eval.costs import count_params
    from eval.wm_adapter import WorldModelPlanning

    model = WorldModelPlanning(wm)
    mcfg = getattr(wm, "cfg", None)
    meta = {
        "model": model_name or (getattr(mcfg, "model", None) or type(wm).__name__),
        "checkpoint": str(checkpoint) if checkpoint is not None else None,
        "model_config": mcfg.to_dict() if hasattr(mcfg, "to_dict") else None,
        # what the forward passes ran at (planning.precision bf16 runs fp32 where the CPU lacks bf16)
        "precision": model.precision,
        **dict(kwargs.pop("meta", None) or {}),
    }
    pol = PlannerPolicy(model, cfg, planner=planner, naive=naive)
    return evaluate(
        jobs,
        seeds,
        policy=pol,
        out_dir=out_dir,
        meta=meta,
        params_loaded=count_params([wm]),
        model_evals_per_action=pol.model_evals_per_action,
        device=model.device,
        **kwargs,
    )

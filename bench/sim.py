"""Simulator throughput: actions per second of GoinavEnv and where the time goes (issue 2).

Usage: ``.venv/bin/python bench/sim.py [--actions 300] [--settings default quality] [--scenes 1 2]``

For each render setting it runs ``--actions`` action blocks (24 PhysX frames, one egocentric render,
the corruption and the prior query each) over a cycle of jobs (canonical, curtain, surprise static
obstacle with occlusion, dynamic obstacle with Gaussian noise), resetting every 30 blocks, and prints:
actions/s over the step loop (resets excluded; their mean cost is printed apart) and the share of
step time spent rendering (update_render + take_picture + get_picture), in PhysX (``scene.step``),
and in our own Python (controller, contact checks, prior query, corruption, bookkeeping; the prior
and corruption shares are also shown on their own). All settings are measured in one process: each
env is warmed up first (every job kind rendered once; the first one pays SAPIEN's first-render cost,
printed), then the actions are split into ``--rounds`` rounds that visit the settings in turn, so a
change in the machine's load hits every setting alike; ``best`` is the best round's actions/s.

Every setting is measured in each scene version of ``--scenes`` (docs/scene.md; default 1 and 2), and a
last table gives scene 2 over scene 1 per setting (actions/s and CPU ms per action, same run).
Settings (``goinav_sim.scene.RenderConfig`` presets): ``default`` is GoinavEnv's default (goinav's
one-pass ``lit`` shader, no shadows); ``cheapest`` is SAPIEN's unlit one-pass ``trivial`` shader;
``minimal`` is SAPIEN's two-pass forward shader; ``quality`` is SAPIEN's deferred default shader with
shadows (for pictures). The machine is shared: other processes' load lowers the
numbers, so the load average is printed alongside, and so is the CPU time per action (all threads
of this process, lavapipe's included), which load changes far less than wall time.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

JOBS = [
    (1, "aligned-canonical"),
    (2, "deformable"),
    (3, "surprise_static_obstacle+occlusion"),
    (4, "surprise_dynamic_obstacle+gaussian"),
]
BLOCKS_PER_EPISODE = 30


KEYS = ("physics", "render", "prior", "corruption", "step")


def _warm(setting: tuple[str, int], jobs: list[dict]):
    """An env for (preset, scene version) that has rendered every job kind once (lavapipe compiles lazily)."""
    from goinav_sim.env import GoinavEnv

    env = GoinavEnv(render_config=setting[0], scene_version=setting[1])
    t0 = time.perf_counter()
    for n, job in enumerate(jobs):
        env.reset(seed=n, options={"job": job})
        for _ in range(3):
            env.step(np.array([0.0, 0.2]))
    return env, time.perf_counter() - t0


def _round(env, jobs: list[dict], n_actions: int, rng: np.random.Generator, acc: dict) -> None:
    """Run ``n_actions`` blocks in episodes of BLOCKS_PER_EPISODE, adding timings into ``acc``."""
    done = 0
    while done < n_actions:
        t = time.perf_counter()
        env.reset(seed=acc["resets"], options={"job": jobs[acc["resets"] % len(jobs)]})
        acc["reset_time"] += time.perf_counter() - t
        acc["resets"] += 1
        before = dict(env.timings)
        c0 = time.process_time()
        for _ in range(min(BLOCKS_PER_EPISODE, n_actions - done)):
            r, phi = 0.4 * np.sqrt(rng.uniform()), rng.uniform(0, 2 * np.pi)
            env.step(np.array([r * np.cos(phi), r * np.sin(phi)]))
            done += 1
        acc["cpu"] += time.process_time() - c0
        for k in KEYS:
            acc[k] += env.timings[k] - before[k]
    acc["actions"] += done


def bench(settings: list[tuple[str, int]], n_actions: int, rounds: int) -> list[dict]:
    """Measure every setting in ``rounds`` interleaved rounds (so load changes hit all alike)."""
    from goinav_sim.jobs import make_job

    jobs = [make_job(layout, cond) for layout, cond in JOBS]
    envs, warm = {}, {}
    for s in settings:
        envs[s], warm[s] = _warm(s, jobs)
    accs = {
        s: dict.fromkeys((*KEYS, "cpu", "reset_time"), 0.0) | {"resets": 0, "actions": 0} for s in settings
    }
    per_round = {s: [] for s in settings}
    rngs = {s: np.random.default_rng(0) for s in settings}
    for _ in range(rounds):
        for s in settings:
            step0, n0 = accs[s]["step"], accs[s]["actions"]
            _round(envs[s], jobs, max(1, n_actions // rounds), rngs[s], accs[s])
            per_round[s].append((accs[s]["actions"] - n0) / (accs[s]["step"] - step0))
    rows = []
    for s in settings:
        a = accs[s]
        total = a["step"]
        rows.append(
            {
                "setting": s[0],
                "scene": s[1],
                "actions": a["actions"],
                "actions_per_s": a["actions"] / total,
                "best_round": max(per_round[s]),
                "cpu_ms": 1000 * a["cpu"] / a["actions"],
                "render": a["render"] / total,
                "physics": a["physics"] / total,
                "python": (total - a["render"] - a["physics"]) / total,
                "prior": a["prior"] / total,
                "corruption": a["corruption"] / total,
                "reset_ms": 1000 * a["reset_time"] / a["resets"],
                "warmup_s": warm[s],
            }
        )
        envs[s].close()
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--actions", type=int, default=300, help="action blocks per setting")
    ap.add_argument("--rounds", type=int, default=5, help="interleaved rounds the actions are split into")
    ap.add_argument(
        "--settings",
        nargs="+",
        default=["default", "cheapest", "minimal", "quality"],
        help="RenderConfig presets",
    )
    ap.add_argument("--scenes", nargs="+", type=int, default=[1, 2], help="scene versions (docs/scene.md)")
    args = ap.parse_args()
    print(
        f"cores: {os.cpu_count()}, LP_NUM_THREADS={os.environ.get('LP_NUM_THREADS', '(unset)')}, "
        f"load average before: {os.getloadavg()[0]:.2f}"
    )
    rows = bench([(p, v) for p in args.settings for v in args.scenes], args.actions, args.rounds)
    print(
        f"{'setting':<10}{'scene':>6}{'actions/s':>10}{'best':>7}{'render':>9}{'physics':>9}{'python':>9}"
        f"{'(prior':>8}{'corrupt)':>10}{'cpu ms/a':>10}{'reset ms':>10}{'warm-up s':>11}"
    )
    for r in rows:
        print(
            f"{r['setting']:<10}{r['scene']:>6}{r['actions_per_s']:>10.1f}{r['best_round']:>7.1f}{r['render']:>9.0%}{r['physics']:>9.0%}"
            f"{r['python']:>9.0%}{r['prior']:>8.0%}{r['corruption']:>10.0%}{r['cpu_ms']:>10.1f}{r['reset_ms']:>10.1f}"
            f"{r['warmup_s']:>11.1f}"
        )
    print(f"load average after: {os.getloadavg()[0]:.2f} (other processes share these cores)")
    by = {(r["setting"], r["scene"]): r for r in rows}
    if 1 in args.scenes and 2 in args.scenes:
        print("scene 2 / scene 1 (same run): actions/s ratio, best-round ratio, CPU ms per action ratio")
        for p in args.settings:
            a, b = by[(p, 1)], by[(p, 2)]
            print(
                f"  {p:<10}{b['actions_per_s'] / a['actions_per_s']:>7.3f}{b['best_round'] / a['best_round']:>7.3f}"
                f"{b['cpu_ms'] / a['cpu_ms']:>7.3f}"
            )
    print(
        "default = GoinavEnv's default (goinav's one-pass lit shader); cheapest = SAPIEN's unlit trivial "
        "shader; minimal = SAPIEN's forward shader; quality = SAPIEN's deferred shader with shadows"
    )


if __name__ == "__main__":
    main()

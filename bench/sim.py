"""Simulator throughput: actions per second of GoinavEnv and where the time goes (issue 2).

Usage: ``.venv/bin/python bench/sim.py [--actions 300] [--settings default quality]``

For each render setting it runs ``--actions`` action blocks (24 PhysX frames, one egocentric render,
the corruption and the prior query each) over a cycle of jobs (canonical, curtain, surprise static
obstacle with occlusion, dynamic obstacle with Gaussian noise), resetting every 30 blocks, and prints:
actions/s over the step loop (resets excluded; their mean cost is printed apart) and the share of
step time spent rendering (update_render + take_picture + get_picture), in PhysX (``scene.step``),
and in our own Python (controller, contact checks, prior query, corruption, bookkeeping; the prior
and corruption shares are also shown on their own). All settings are measured in one process, one
after the other, after a warm-up that pays SAPIEN's first-render cost (printed too).

Settings (``goinav_sim.scene.RenderConfig`` presets): ``default`` is GoinavEnv's default (SAPIEN's
minimal forward shader, lit, no shadows); ``cheapest`` is SAPIEN's unlit one-pass ``trivial`` shader;
``quality`` is SAPIEN's deferred default shader with shadows (for pictures). The machine is shared: other processes' load lowers the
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


def bench(setting: str, n_actions: int) -> dict:
    from goinav_sim.env import GoinavEnv
    from goinav_sim.jobs import make_job

    jobs = [make_job(layout, cond) for layout, cond in JOBS]
    env = GoinavEnv(render_config=setting)
    t0 = time.perf_counter()
    env.reset(seed=0, options={"job": jobs[0]})
    for _ in range(3):
        env.step(np.array([0.0, 0.2]))
    warm = time.perf_counter() - t0
    rng = np.random.default_rng(0)
    keys = ("physics", "render", "prior", "corruption", "step")
    acc = dict.fromkeys(keys, 0.0)
    resets, reset_time, done = 0, 0.0, 0
    cpu_steps = 0.0
    while done < n_actions:
        t = time.perf_counter()
        env.reset(seed=resets, options={"job": jobs[resets % len(jobs)]})
        reset_time += time.perf_counter() - t
        resets += 1
        before = dict(env.timings)
        c0 = time.process_time()
        for _ in range(min(BLOCKS_PER_EPISODE, n_actions - done)):
            r, phi = 0.4 * np.sqrt(rng.uniform()), rng.uniform(0, 2 * np.pi)
            env.step(np.array([r * np.cos(phi), r * np.sin(phi)]))
            done += 1
        cpu_steps += time.process_time() - c0
        for k in keys:
            acc[k] += env.timings[k] - before[k]
    env.close()
    total = acc["step"]
    python = total - acc["render"] - acc["physics"]
    return {
        "setting": setting,
        "actions": done,
        "actions_per_s": done / total,
        "cpu_ms": 1000 * cpu_steps / done,
        "render": acc["render"] / total,
        "physics": acc["physics"] / total,
        "python": python / total,
        "prior": acc["prior"] / total,
        "corruption": acc["corruption"] / total,
        "reset_ms": 1000 * reset_time / resets,
        "warmup_s": warm,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--actions", type=int, default=300, help="action blocks per setting")
    ap.add_argument(
        "--settings", nargs="+", default=["default", "cheapest", "quality"], help="RenderConfig presets"
    )
    args = ap.parse_args()
    print(
        f"cores: {os.cpu_count()}, LP_NUM_THREADS={os.environ.get('LP_NUM_THREADS', '(unset)')}, "
        f"load average before: {os.getloadavg()[0]:.2f}"
    )
    rows = [bench(s, args.actions) for s in args.settings]
    print(
        f"{'setting':<10}{'actions/s':>10}{'render':>9}{'physics':>9}{'python':>9}"
        f"{'(prior':>8}{'corrupt)':>10}{'cpu ms/a':>10}{'reset ms':>10}{'warm-up s':>11}"
    )
    for r in rows:
        print(
            f"{r['setting']:<10}{r['actions_per_s']:>10.1f}{r['render']:>9.0%}{r['physics']:>9.0%}"
            f"{r['python']:>9.0%}{r['prior']:>8.0%}{r['corruption']:>10.0%}{r['cpu_ms']:>10.1f}{r['reset_ms']:>10.1f}"
            f"{r['warmup_s']:>11.1f}"
        )
    print(f"load average after: {os.getloadavg()[0]:.2f} (other processes share these cores)")
    print(
        "default = GoinavEnv's default (minimal shader, lit, no shadows); cheapest = unlit trivial shader; "
        "quality = deferred shader with shadows"
    )


if __name__ == "__main__":
    main()

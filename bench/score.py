"""Benchmark `goinav score`: 654 rollouts (218 jobs x 3 seeds) scored end to end, and the geodesic
fields against a heapq Dijkstra measured in the same run.

Usage: ``.venv/bin/python bench/score.py [--repeats 3] [--naive-fields 6]``

The suite is goinav-v1's (``goinav_data.suite`` over ``datasets/goinav-v1.toml``, no simulation) when
that code is present, else the synthetic A.1.6 suite of ``tests/score_factories.py``; the rollouts
are synthetic detours, straight lines, stalls and overshoots (up to 70 blocks). "End to end" is
:func:`eval.score.score_directory`: read and validate run.json, the suite and rollouts.parquet,
compute every distance field, score and aggregate. Target (issue 4): at most 5 s on 2 cores.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from geodesic_reference import dijkstra_field  # noqa: E402
from score_factories import make_run, synthetic_rollout, synthetic_suite_jobs, write_suite  # noqa: E402

from eval import score as sc  # noqa: E402
from eval.geodesic import GeodesicOracle  # noqa: E402

SEEDS = (42, 43, 44)


def build_suite(path: Path) -> str:
    """Write the benchmark suite to ``path``; returns where it came from."""
    recipe = ROOT / "datasets" / "goinav-v1.toml"
    try:
        from goinav_data.recipe import load_recipe
        from goinav_data.suite import write_suite as write_v1

        if recipe.is_file():
            write_v1(load_recipe(recipe), path)
            return "goinav-v1 (goinav_data.suite)"
    except ImportError:
        pass
    write_suite(path, synthetic_suite_jobs())
    return "synthetic A.1.6 suite (tests/score_factories.py)"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--repeats", type=int, default=3, help="end-to-end repetitions (best and median reported)"
    )
    ap.add_argument(
        "--naive-fields", type=int, default=6, help="fields computed by heapq Dijkstra for the ratio"
    )
    args = ap.parse_args()

    tmp = Path(tempfile.mkdtemp(prefix="goinav-bench-score-"))
    source = build_suite(tmp / "suite.parquet")
    suite = sc.read_suite(tmp / "suite.parquet")
    jobs = [suite.job(r) for r in range(suite.jobs.height)]
    rows = [(j["job_id"], s, p, False) for j in jobs for s in SEEDS for p in [synthetic_rollout(j, s)]]
    make_run(tmp / "results" / "bench", "bench", tmp / "suite.parquet", rows, SEEDS)
    n = len(rows)
    points = sum(len(r[2]) for r in rows)

    times = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        report = sc.score_directory(tmp / "results")
        times.append(time.perf_counter() - t0)
    fields = report.fields_computed
    g = report.runs[0].groups

    # The distance fields alone, batched, then the same fields one at a time by heapq Dijkstra.
    fast_times = []
    for _ in range(args.repeats):
        oracle = GeodesicOracle()
        keys = [oracle.add(j["physical_boxes"], (j["goal_x"], j["goal_z"])) for j in jobs]
        t0 = time.perf_counter()
        oracle.compute_missing()
        fast_times.append(time.perf_counter() - t0)
    t_fast = min(fast_times)
    sample = sorted(set(keys))[:: max(1, len(set(keys)) // args.naive_fields)][: args.naive_fields]
    inv = {fid: k for k, fid in oracle._field_of_key.items()}
    t0 = time.perf_counter()
    naive = [dijkstra_field(oracle.grid(inv[f][0]), inv[f][1:]) for f in sample]
    t_naive = (time.perf_counter() - t0) / len(sample)
    worst = 0.0
    for f, ref in zip(sample, naive, strict=True):
        fast = oracle.field(f)
        assert np.array_equal(np.isinf(fast), np.isinf(ref))
        fin = np.isfinite(ref)
        worst = max(worst, float(np.abs(fast[fin] - ref[fin]).max()))
    per_fast = t_fast / max(1, oracle.fields_computed)

    print(
        f"suite: {source}; {suite.jobs.height} jobs x {len(SEEDS)} seeds = {n} rollouts, {points} positions"
    )
    print(
        f"score end to end: best {min(times):.3f} s, median {statistics.median(times):.3f} s "
        f"over {args.repeats} runs -> {n / min(times):.0f} rollouts/s (target <= 5 s)"
    )
    print(f"distance fields: {fields} distinct (rigid boxes, goal cell) fields for {suite.jobs.height} jobs")
    print(
        f"fields batched (best of {args.repeats}): {t_fast:.3f} s ({per_fast * 1e3:.2f} ms/field); heapq Dijkstra: {t_naive * 1e3:.1f} ms/field "
        f"over {len(sample)} fields -> {t_naive / per_fast:.1f}x faster (naive for all fields would take "
        f"{t_naive * fields:.1f} s); max |fast - Dijkstra| = {worst:.1e} m"
    )
    print(
        "check: aligned SR {:.2f} ± {:.2f}, inconsistent SR {:.2f} ± {:.2f}, SoftSPL {:.2f} ± {:.2f}".format(
            g["aligned"].sr,
            g["aligned"].sr_std,
            g["inconsistent"].sr,
            g["inconsistent"].sr_std,
            g["inconsistent"].softspl,
            g["inconsistent"].softspl_std,
        )
    )


if __name__ == "__main__":
    main()

"""Benchmark `goinav diagnose` on a trained run: the default clips and starts (2500, 150) and the quick
`--clips 200 --starts 20`, timed end to end in one process each (model load, clips, ranking study).

Usage: ``.venv/bin/python bench/diagnose.py RUN DATASET [--threads 2] [--quick-only]``

Targets (issue 15): the `cpu` GeoMamba-WM on goinav-v1 under 10 minutes with the defaults and under
2 minutes quick, on 2 cores. Writes its outputs under a temporary folder, not RUN/diagnostics.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run(
    run_dir: Path, dataset: Path, clips: int | None, starts: int | None, threads: int, out: Path
) -> float:
    cmd = [sys.executable, "-m", "goinav_cli", "diagnose", "--checkpoint", str(run_dir), "--dataset", str(dataset),
           "--threads", str(threads), "--out", str(out)]  # fmt: skip
    if clips is not None:
        cmd += ["--clips", str(clips), "--starts", str(starts)]
    t0 = time.perf_counter()
    res = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if res.returncode:
        sys.exit(f"diagnose failed ({res.returncode}): {res.stderr.strip()[-400:]}")
    return wall


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--quick-only", action="store_true", help="Only the --clips 200 --starts 20 run.")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        quick = run(args.run, args.dataset, 200, 20, args.threads, Path(tmp) / "quick")
        print(f"--clips 200 --starts 20: {quick:7.1f} s (target < 120 s)")
        if not args.quick_only:
            full = run(args.run, args.dataset, None, None, args.threads, Path(tmp) / "default")
            print(f"defaults (2500 clips, 150 starts): {full:7.1f} s (target < 600 s)")


if __name__ == "__main__":
    main()

"""Inference cost metrics of a policy (paper A.2.7, Table 8), written to ``run.json`` under ``costs``.

``params_loaded`` (every parameter held while acting, frozen encoders included),
``latency_ms_median`` / ``latency_ms_p95`` (observation in to action out, batch of 1),
``gflops_per_action`` (``torch.utils.flop_counter.FlopCounterMode``), ``model_evals_per_action``
(iterations x candidates x horizon for CEM) and ``peak_mem_mb``. :func:`runtime_info` records what
they were measured on (device, torch version and threads, ``batch_envs``), because CPU float rounding
depends on both the thread count and the batch shape.

How each metric is counted on CUDA and on the CPU: docs/evaluation.md, section "Inference costs".
"""

from __future__ import annotations

import contextlib
import math
import resource
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

_STATUS = Path("/proc/self/status")
_CLEAR_REFS = Path("/proc/self/clear_refs")


def runtime_info(**settings: Any) -> dict[str, Any]:
    """Versions, torch thread count and the given settings (batch_envs, workers, device)."""
    import os
    import platform
    import sys

    info: dict[str, Any] = {"python": platform.python_version(), "cpus": os.cpu_count()}
    torch = sys.modules.get("torch")  # reference policies never load torch; do not import it for them
    if torch is not None:
        info.update({"torch": torch.__version__, "torch_threads": torch.get_num_threads()})
    info.update({k: (str(v) if v is not None and not isinstance(v, int | float | str | bool) else v)
                 for k, v in settings.items()})  # fmt: skip
    return info


def count_params(modules: Iterable[Any]) -> int:
    """Parameter count over torch modules, each tensor once (shared weights count once)."""
    seen: set[int] = set()
    total = 0
    for m in modules:
        for p in m.parameters():
            if id(p) not in seen:
                seen.add(id(p))
                total += p.numel()
    return total


def _status_kb(field_name: str) -> int | None:
    try:
        for line in _STATUS.read_text().splitlines():
            if line.startswith(field_name + ":"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def rss_bytes() -> int:
    """Current resident set size of this process."""
    kb = _status_kb("VmRSS")
    if kb is None:  # not Linux: ru_maxrss is the best available bound
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    return kb * 1024


def _reset_peak_rss() -> bool:
    """Reset the kernel's peak-RSS counter (VmHWM) of this process; False where unsupported."""
    try:
        _CLEAR_REFS.write_text("5")
        return True
    except OSError:
        return False


def _peak_rss_bytes() -> int:
    kb = _status_kb("VmHWM")
    return kb * 1024 if kb is not None else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


@contextlib.contextmanager
def measure_peak_memory(device: Any = None):
    """Context manager yielding a dict whose ``peak_mem_mb`` is set on exit (see the module text)."""
    out: dict[str, float] = {}
    cuda = False
    if device is not None:
        import torch

        cuda = torch.device(device).type == "cuda" and torch.cuda.is_available()
    if cuda:
        import torch

        torch.cuda.synchronize(device)
        torch.cuda.reset_peak_memory_stats(device)
        yield out
        torch.cuda.synchronize(device)
        out["peak_mem_mb"] = torch.cuda.max_memory_allocated(device) / 2**20
        return
    before = rss_bytes()
    _reset_peak_rss()
    yield out
    out["peak_mem_mb"] = max(0, _peak_rss_bytes() - before) / 2**20


def count_gflops(fn: Callable[[], Any]) -> tuple[Any, float]:
    """Run ``fn`` under torch's FLOP counter: (its result, GFLOPs)."""
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        result = fn()
    return result, counter.get_total_flops() / 1e9


def percentile(values: Iterable[float], q: float) -> float:
    v = np.asarray(list(values), dtype=np.float64)
    return float(np.percentile(v, q)) if len(v) else math.nan


@dataclass
class CostMeter:
    """Collects per-action latencies and one instrumented action (FLOPs, memory) during a run."""

    params_loaded: int = 0
    model_evals_per_action: int = 0
    device: Any = None
    latencies_ms: list[float] = field(default_factory=list)
    gflops_per_action: float | None = None
    peak_mem_mb: float | None = None

    @property
    def instrumented(self) -> bool:
        return self.gflops_per_action is not None

    def instrument(self, fn: Callable[[], Any], actions: int = 1) -> Any:
        """Run one action selection under the FLOP counter and the memory probe (its latency is not
        recorded: the counter slows it). ``actions``: how many environments that one call decides for
        (a batched call); the FLOPs are divided by it, the peak memory is the whole call's."""
        from torch.utils.flop_counter import FlopCounterMode

        # Entering the counter the first time imports much of torch (dynamo): do it before the probe,
        # so the import's memory is not counted as the action's.
        with FlopCounterMode(display=False):
            pass
        with measure_peak_memory(self.device) as mem:
            result, gf = count_gflops(fn)
        self.gflops_per_action = gf / max(1, int(actions))
        self.peak_mem_mb = mem["peak_mem_mb"]
        return result

    def timed(
        self, fn: Callable[[], Any], clock: Callable[[], float] = time.perf_counter
    ) -> tuple[Any, float]:
        t0 = clock()
        result = fn()
        ms = (clock() - t0) * 1e3
        self.latencies_ms.append(ms)
        return result, ms

    def summary(self) -> dict[str, Any]:
        """The ``costs`` record of run.json (None where nothing was measured)."""
        lat = self.latencies_ms

        def r(x: float | None, nd: int = 3) -> float | None:
            return None if x is None or (isinstance(x, float) and math.isnan(x)) else round(float(x), nd)

        return {
            "params_loaded": int(self.params_loaded),
            "latency_ms_median": r(percentile(lat, 50)) if lat else None,
            "latency_ms_p95": r(percentile(lat, 95)) if lat else None,
            "gflops_per_action": r(self.gflops_per_action, 4),
            "model_evals_per_action": int(self.model_evals_per_action),
            "peak_mem_mb": r(self.peak_mem_mb, 2),
            "latency_samples": len(lat),
        }

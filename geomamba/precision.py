"""Numeric precision of the world model's forward passes: "fp32" or "bf16" (bfloat16 autocast).

``train.precision`` (the world-model phases) and ``planning.precision`` (encoding and CEM rollouts
in ``goinav eval``) name one of :data:`PRECISIONS`. :func:`resolve` turns a request into what runs:
"bf16" only where the device computes bfloat16 natively (CPU: AVX-512 BF16 or AMX; CUDA: compute
capability 8.0 or newer), else "fp32" with one logged line per device and request (emulated bf16 is
slower than fp32 and no more useful). :func:`autocast` is the context around the forward passes;
"fp32" enters no autocast at all, so it is today's arithmetic bit for bit. Weights, optimizer state,
EMA copies, losses (``F.mse_loss`` runs in float32 under autocast) and the CEM cost (float64) stay
full precision.

What bf16 changes and the measured ratios: docs/training.md and docs/evaluation.md, "Precision".
"""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Callable

import torch

from geomamba.config import PRECISIONS

CPU_BF16_FLAGS = ("avx512_bf16", "amx_bf16")
"""/proc/cpuinfo flags of native bfloat16 arithmetic (used when torch cannot say)."""

_logged: set[tuple[str, str]] = set()
_emulate = False


def _stderr(msg: str) -> None:
    print(msg, file=sys.stderr)


def _cpuinfo_flags() -> set[str]:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


def cpu_bf16_supported() -> bool:
    """True when this CPU has native bfloat16 matrix arithmetic (AVX-512 BF16 or AMX tiles). Asks
    torch (cpuid, which also sees whether the OS enabled the registers); its private probes may be
    missing in another torch, then the /proc/cpuinfo flags decide."""
    probes = [getattr(torch.cpu, n, None) for n in ("_is_avx512_bf16_supported", "_is_amx_tile_supported")]
    if all(p is not None for p in probes):
        return any(bool(p()) for p in probes)
    return bool(_cpuinfo_flags() & set(CPU_BF16_FLAGS))


def bf16_supported(device: str | torch.device = "cpu") -> bool:
    """Native bfloat16 on ``device`` (a CPU per :func:`cpu_bf16_supported`; CUDA per torch)."""
    dev = torch.device(device)
    if _emulate:
        return True
    if dev.type == "cuda":
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported(including_emulation=False)
    if dev.type == "cpu":
        return cpu_bf16_supported()
    return False


@contextlib.contextmanager
def emulate_bf16():
    """Within it, every device counts as bf16-capable, so "bf16" runs where torch only emulates it
    (slower than fp32, same rounding): for tests and for measuring bf16's effect on results on a CPU
    without AVX-512 BF16. Never for timings."""
    global _emulate
    before, _emulate = _emulate, True
    try:
        yield
    finally:
        _emulate = before


def check(precision: str, key: str = "precision") -> str:
    """``precision`` if it is one of :data:`PRECISIONS`, else a ValueError naming ``key``."""
    if precision not in PRECISIONS:
        raise ValueError(f"{key}={precision!r}: expected one of {', '.join(PRECISIONS)}")
    return precision


def resolve(
    precision: str,
    device: str | torch.device = "cpu",
    log: Callable[[str], None] | None = None,
    what: str = "",
) -> str:
    """The precision that runs for a requested one: "bf16" falls back to "fp32" where ``device`` has
    no native bfloat16, logged once per (device, ``what``) through ``log`` (default stderr)."""
    check(precision)
    dev = torch.device(device)
    if precision == "fp32" or bf16_supported(dev):
        return precision
    if (dev.type, what) not in _logged:
        _logged.add((dev.type, what))
        flags = "AVX-512 BF16 / AMX" if dev.type == "cpu" else "bf16 compute"
        (log or _stderr)(f"{what + ': ' if what else ''}bf16 asked for, but this {dev.type} has no native {flags}: "
                         "running fp32")  # fmt: skip
    return "fp32"


def autocast(precision: str, device: str | torch.device = "cpu"):
    """The context for forward passes at a resolved ``precision``: bfloat16 autocast on ``device``'s
    type for "bf16", no autocast at all for "fp32"."""
    if check(precision) == "fp32":
        return contextlib.nullcontext()
    return torch.autocast(torch.device(device).type, dtype=torch.bfloat16)

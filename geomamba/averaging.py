"""Weight averaging of a phase's epoch ends (stochastic weight averaging, Izmailov et al. 2018).

``average_checkpoints(paths)`` is the uniform mean of the ``model.`` tensors of checkpoints of one
run, accumulated in float64 in the order given and cast back to each tensor's dtype, so the same
files give the same bytes. The checkpoints must hold the same tensors with the same shapes and
dtypes, and agree exactly on any tensor that is not floating point (a count is no weight to average).
``write_average`` stores the mean as a checkpoint (no optimizer, no RNG: nothing resumes from it)
whose metadata names the files averaged. The trainer uses it when ``train.average_epochs`` > 0: the
next phase starts from, and is taught by, the average instead of the best-validation checkpoint.
How it is used: docs/training.md, "Weight averaging"; what it measured: docs/model.md,
"Weight averaging of stage 1, seed by seed".
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
from safetensors import safe_open

from geomamba.tensor_files import write_safetensors

MODEL_PREFIX = "model."


def _model_tensors(path: Path) -> dict[str, torch.Tensor]:
    with safe_open(str(path), framework="pt") as f:
        return {k: f.get_tensor(k) for k in f.keys() if k.startswith(MODEL_PREFIX)}


def average_checkpoints(paths: list[str | Path]) -> dict[str, torch.Tensor]:
    """The uniform mean of the checkpoints' ``model.`` tensors; ValueError when there are none or
    when they hold different tensors (names, shapes, dtypes, or unequal non-float tensors)."""
    if not paths:
        raise ValueError("nothing to average: no checkpoints given")
    total: dict[str, torch.Tensor] = {}
    dtypes: dict[str, torch.dtype] = {}
    first = Path(paths[0])
    for path in map(Path, paths):
        tensors = _model_tensors(path)
        if not tensors:
            raise ValueError(f"{path}: no model tensors to average")
        if total and tensors.keys() != total.keys():
            extra = sorted(tensors.keys() ^ total.keys())[0]
            raise ValueError(f"{path} and {first} hold different tensors ({extra})")
        for k, v in tensors.items():
            if k not in total:
                dtypes[k] = v.dtype
                total[k] = v.to(torch.float64) if v.is_floating_point() else v.clone()
                continue
            ref = total[k]
            if v.shape != ref.shape or v.dtype != dtypes[k]:
                raise ValueError(f"{path} and {first} differ in the shape or dtype of {k}")
            if v.is_floating_point():
                ref += v.to(torch.float64)
            elif not torch.equal(ref, v):
                raise ValueError(f"{path} and {first} differ in {k}, which is not a weight")
    n = len(paths)
    return {k: (v / n).to(dtypes[k]) if v.is_floating_point() else v for k, v in total.items()}


def write_average(out: str | Path, paths: list[str | Path], metadata: dict[str, str]) -> Path:
    """Write the mean of ``paths`` (:func:`average_checkpoints`) to ``out`` with ``metadata`` plus
    ``average_of``, the averaged files' names in order; atomically, reproducible bytes."""
    tensors = average_checkpoints(paths)
    meta = dict(metadata, average_of=json.dumps([Path(p).name for p in paths]))
    write_safetensors(Path(out), tensors, meta)
    return Path(out)

"""Safetensors files with reproducible bytes: the one writer of geomamba's checkpoints and weights.

Task card (docs/training.md, "Reproducible checkpoint bytes"):
- safetensors (0.8) writes its ``__metadata__`` map in an order drawn afresh for every file (a Rust
  HashMap with a random hasher): two saves of the same tensors and metadata, even in one process,
  give files whose headers differ, so their sha256 differs although every tensor is bit-identical.
- :func:`safetensors_bytes` serialises with safetensors, then rewrites the header with the metadata
  keys sorted; the tensor entries keep safetensors' order and offsets (relative to the data, so the
  data bytes are unchanged), the header is padded with spaces to a multiple of 8 bytes as
  safetensors pads it. The result is a file ``safetensors.safe_open`` reads as before.
- :func:`write_safetensors` writes those bytes atomically (goinav_sim.files): a seed in, one sha256 out.
"""

from __future__ import annotations

import json
import os
import struct

import torch

from goinav_sim.files import write_atomic

HEADER_ALIGN = 8
"""Bytes the header's length is padded to (safetensors pads with spaces to 8)."""


def safetensors_bytes(tensors: dict[str, torch.Tensor], metadata: dict[str, str] | None = None) -> bytes:
    """The safetensors serialisation of ``tensors`` (contiguous CPU copies) and ``metadata``, with the
    metadata in sorted key order: the same bytes for the same inputs, whatever the process."""
    from safetensors.torch import save

    raw = save({k: v.detach().contiguous().cpu() for k, v in tensors.items()}, metadata=metadata)
    (n,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8 : 8 + n])
    meta = header.pop("__metadata__", None)
    ordered = ({"__metadata__": dict(sorted(meta.items()))} if meta is not None else {}) | header
    text = json.dumps(ordered, separators=(",", ":"), ensure_ascii=False).encode()
    text += b" " * (-len(text) % HEADER_ALIGN)
    return struct.pack("<Q", len(text)) + text + raw[8 + n :]


def write_safetensors(
    path: str | os.PathLike, tensors: dict[str, torch.Tensor], metadata: dict[str, str] | None = None
) -> None:
    """Write :func:`safetensors_bytes` to ``path`` atomically (a killed writer leaves no half file)."""
    write_atomic(path, safetensors_bytes(tensors, metadata))

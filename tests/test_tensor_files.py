"""geomamba.tensor_files: a safetensors file's bytes depend only on its tensors and metadata (the
metadata sorted, where safetensors 0.8 orders it afresh for every file), and the file reads back
through safetensors as before."""

from __future__ import annotations

import hashlib
import json
import struct
import subprocess
import sys

import torch
from safetensors import safe_open
from safetensors.torch import save

from geomamba.tensor_files import HEADER_ALIGN, safetensors_bytes, write_safetensors

META = {"format_version": "1", "config": '{"a": 1}', "position": '{"step": 3}', "optimizer": "{}", "é": "ü"}


def _tensors() -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    return {
        "model.w": torch.randn(3, 4, generator=g),
        "model.b": torch.randn(4, generator=g).to(torch.bfloat16),
        "rng.torch": torch.arange(7, dtype=torch.uint8),
    }


def test_the_same_tensors_and_metadata_write_the_same_bytes(tmp_path):
    shas = set()
    for i in range(20):  # safetensors' own save gives several headers over 20 saves (measured: 14)
        write_safetensors(tmp_path / f"{i}.safetensors", _tensors(), META)
        shas.add(hashlib.sha256((tmp_path / f"{i}.safetensors").read_bytes()).hexdigest())
    assert len(shas) == 1
    # another process (another hasher seed for safetensors' map) writes the same bytes too
    code = (
        "import sys, torch; sys.path[:0] = [sys.argv[2]]\n"
        "from test_tensor_files import META, _tensors\n"
        "from geomamba.tensor_files import write_safetensors\n"
        "write_safetensors(sys.argv[1], _tensors(), META)\n"
    )
    other = tmp_path / "other.safetensors"
    subprocess.run([sys.executable, "-c", code, str(other), str(__import__("pathlib").Path(__file__).parent)],
                   check=True, timeout=120)  # fmt: skip
    assert hashlib.sha256(other.read_bytes()).hexdigest() in shas


def test_the_file_reads_back_as_safetensors_wrote_it(tmp_path):
    path = tmp_path / "x.safetensors"
    write_safetensors(path, _tensors(), META)
    with safe_open(str(path), framework="pt") as f:
        assert f.metadata() == META
        assert list(f.keys()) == sorted(_tensors())
        for k, v in _tensors().items():
            assert torch.equal(f.get_tensor(k), v) and f.get_tensor(k).dtype == v.dtype
    data = path.read_bytes()
    (n,) = struct.unpack("<Q", data[:8])
    assert n % HEADER_ALIGN == 0
    header = json.loads(data[8 : 8 + n])
    assert list(header)[0] == "__metadata__" and list(header["__metadata__"]) == sorted(META)
    raw = save(_tensors(), metadata=META)  # the tensor bytes are safetensors' own, unchanged
    (m,) = struct.unpack("<Q", raw[:8])
    assert data[8 + n :] == raw[8 + m :]


def test_no_metadata_and_no_tensors():
    for tensors, meta in (({"a": torch.zeros(2)}, None), ({}, {"k": "v"}), ({}, None)):
        data = safetensors_bytes(tensors, meta)
        assert data == safetensors_bytes(tensors, meta)
        (n,) = struct.unpack("<Q", data[:8])
        assert json.loads(data[8 : 8 + n]).get("__metadata__") == meta


def test_the_trainers_checkpoints_go_through_it(tmp_path):
    import geomamba.train as T

    for name in ("a", "b"):
        T._atomic_save(_tensors(), tmp_path / f"{name}.safetensors", META)
    assert (tmp_path / "a.safetensors").read_bytes() == (tmp_path / "b.safetensors").read_bytes()

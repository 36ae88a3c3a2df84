"""Weight averaging of epoch ends (geomamba.averaging; docs/training.md, "Weight averaging"):
the mean itself, its refusals, reproducible bytes, and the trainer's stage 2 starting from it."""

import json

import pytest
import torch
from safetensors import safe_open

from geomamba.averaging import average_checkpoints, write_average
from geomamba.tensor_files import write_safetensors
from geomamba.train import read_checkpoint, train
from tests.test_train import cfg_small, source

torch.set_num_threads(1)


def _ckpt(path, **tensors):
    write_safetensors(path, tensors, {"format_version": "1"})
    return path


def test_the_mean_of_model_tensors_in_their_dtype(tmp_path):
    a = _ckpt(tmp_path / "a.safetensors", **{"model.w": torch.tensor([1.0, 2.0]), "model.h": torch.tensor([1.0], dtype=torch.bfloat16),
              "model.n": torch.tensor([3]), "optim.0.exp_avg": torch.tensor([9.0])})  # fmt: skip
    b = _ckpt(tmp_path / "b.safetensors", **{"model.w": torch.tensor([2.0, 4.0]), "model.h": torch.tensor([2.0], dtype=torch.bfloat16),
              "model.n": torch.tensor([3]), "optim.0.exp_avg": torch.tensor([0.0])})  # fmt: skip
    c = _ckpt(tmp_path / "c.safetensors", **{"model.w": torch.tensor([0.0, 0.0]), "model.h": torch.tensor([0.0], dtype=torch.bfloat16),
              "model.n": torch.tensor([3]), "optim.0.exp_avg": torch.tensor([0.0])})  # fmt: skip
    mean = average_checkpoints([a, b, c])
    assert set(mean) == {"model.w", "model.h", "model.n"}  # optimizer state is no weight
    assert torch.equal(mean["model.w"], torch.tensor([1.0, 2.0]))
    assert mean["model.h"].dtype == torch.bfloat16 and float(mean["model.h"]) == 1.0
    assert torch.equal(mean["model.n"], torch.tensor([3]))
    assert torch.equal(average_checkpoints([a])["model.w"], torch.tensor([1.0, 2.0]))


def test_it_refuses_checkpoints_that_are_not_one_model(tmp_path):
    a = _ckpt(tmp_path / "a.safetensors", **{"model.w": torch.ones(2), "model.n": torch.tensor([1])})
    with pytest.raises(ValueError, match="no checkpoints"):
        average_checkpoints([])
    other = _ckpt(tmp_path / "o.safetensors", **{"model.v": torch.ones(2), "model.n": torch.tensor([1])})
    with pytest.raises(ValueError, match="different tensors"):
        average_checkpoints([a, other])
    wide = _ckpt(tmp_path / "s.safetensors", **{"model.w": torch.ones(3), "model.n": torch.tensor([1])})
    with pytest.raises(ValueError, match="shape or dtype"):
        average_checkpoints([a, wide])
    half = _ckpt(
        tmp_path / "h.safetensors", **{"model.w": torch.ones(2).half(), "model.n": torch.tensor([1])}
    )
    with pytest.raises(ValueError, match="shape or dtype"):
        average_checkpoints([a, half])
    count = _ckpt(tmp_path / "n.safetensors", **{"model.w": torch.ones(2), "model.n": torch.tensor([2])})
    with pytest.raises(ValueError, match="not a weight"):
        average_checkpoints([a, count])
    empty = _ckpt(tmp_path / "e.safetensors", **{"optim.0.x": torch.ones(1)})
    with pytest.raises(ValueError, match="no model tensors"):
        average_checkpoints([empty])


def test_written_average_names_its_sources_and_has_reproducible_bytes(tmp_path):
    g = torch.Generator().manual_seed(0)
    paths = [
        _ckpt(tmp_path / f"e{k}.safetensors", **{"model.w": torch.randn(64, generator=g)}) for k in range(3)
    ]
    one = write_average(tmp_path / "one.safetensors", paths, {"format_version": "1", "position": "{}"})
    two = write_average(tmp_path / "two.safetensors", paths, {"format_version": "1", "position": "{}"})
    assert one.read_bytes() == two.read_bytes()
    with safe_open(str(one), framework="pt") as f:
        assert json.loads(f.metadata()["average_of"]) == [
            "e0.safetensors",
            "e1.safetensors",
            "e2.safetensors",
        ]
        w = f.get_tensor("model.w")
    ref = (sum(read_checkpoint(p)[0]["model.w"].double() for p in paths) / 3).float()
    assert torch.equal(w, ref)


def _model(path):
    return {k: v for k, v in read_checkpoint(path)[0].items() if k.startswith("model.")}


def test_stage_2_starts_from_and_is_taught_by_the_average(tmp_path, monkeypatch):
    """train.average_epochs=2: aligned_epoch0/1 are kept and averaged into aligned_average; with a zero
    stage-2 learning rate the online weights stay where stage 2 started, so they are the average's
    (the EMA shadows still move towards them); without averaging they are aligned_best's."""
    import geomamba.train as trainer

    teachers, load = [], trainer.load_model
    monkeypatch.setattr(trainer, "load_model", lambda path, *a: teachers.append(path.name) or load(path, *a))
    cfg = cfg_small("train.stage1_epochs=3", "train.average_epochs=2", "train.stage2_lr=0.0")
    src = source(cfg)
    train(cfg, tmp_path / "avg", src, val_batches=src, log=lambda s: None)
    assert teachers == ["aligned_average.safetensors"]
    ck = tmp_path / "avg" / "checkpoints"
    assert {p.name for p in ck.glob("aligned_epoch*")} == {
        "aligned_epoch1.safetensors",
        "aligned_epoch2.safetensors",
    }
    mean = _model(ck / "aligned_average.safetensors")
    e1, e2 = _model(ck / "aligned_epoch1.safetensors"), _model(ck / "aligned_epoch2.safetensors")
    for k in mean:
        assert torch.equal(mean[k], ((e1[k].double() + e2[k].double()) / 2).to(e1[k].dtype)), k
    _, meta = read_checkpoint(ck / "aligned_average.safetensors")
    assert meta["position"]["epoch"] == 3 and meta["config"]["train"]["average_epochs"] == 2
    online = [k for k in mean if ".shadow." not in k]
    assert online and any(not torch.equal(e1[k], e2[k]) for k in online)
    final = _model(ck / "variational_last.safetensors")
    assert all(torch.equal(final[k], mean[k]) for k in online)
    plain = tmp_path / "plain"
    cfg0 = cfg_small("train.stage1_epochs=3", "train.stage2_lr=0.0")
    train(cfg0, plain, src, val_batches=src, log=lambda s: None)
    assert teachers[1:] == ["aligned_best.safetensors"]
    assert not any((plain / "checkpoints").glob("aligned_epoch*"))
    assert not any((plain / "checkpoints").glob("*_average*"))
    best, final0 = (
        _model(plain / "checkpoints" / "aligned_best.safetensors"),
        _model(plain / "checkpoints" / "variational_last.safetensors"),
    )
    assert all(torch.equal(final0[k], best[k]) for k in online)

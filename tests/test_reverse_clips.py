"""Time-reversed training clips (``train.reverse_fraction``, ``geomamba.data.reverse_clip``).

A reversed clip is its frames in reverse order with the displacements between them as actions, and
only free-motion clips (every block moved by its action) are reversed; reversing twice gives the
clip back; in a training batch a reversed clip's tokens and geometry are the plain batch's flipped in
time and its actions the plain ones negated and reversed (to the 1 cm of free motion); the draw is a
function of the seed, and validation batches are never reversed.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from geomamba.config import preset
from geomamba.data import FREE_MOTION, TrainData, is_free_motion, reverse_clip
from tests.data_factories import TINY_ENCODER, tiny_dataset, tiny_feature_cache  # noqa: F401  (session fixtures)

torch.set_num_threads(1)


def _item(jitter: float = 0.0) -> dict:
    actions = np.array([[0.1, 0.3], [0.2, 0.3], [-0.1, 0.4]], np.float32)
    start = np.array([[0.5, -1.0]])
    positions = np.concatenate([start, start + np.cumsum(actions, 0)])
    positions[2] += jitter
    return {"features": np.arange(4 * 3 * 2, dtype=np.float16).reshape(4, 3, 2), "actions": actions,
            "positions": positions, "frames": np.arange(5, 9), "prior": np.random.default_rng(0).random((4, 8, 5)),
            "view_id": "v"}  # fmt: skip


def test_reverse_clip_plays_a_free_clip_backwards():
    it = _item()
    assert is_free_motion(it) and not is_free_motion(_item(jitter=2 * FREE_MOTION))
    r = reverse_clip(it)
    assert r["frames"].tolist() == [8, 7, 6, 5] and r["view_id"] == "v"
    for k in ("features", "prior", "positions"):
        assert np.array_equal(r[k], it[k][::-1])
    np.testing.assert_allclose(r["actions"], -it["actions"][::-1], atol=1e-6)
    back = reverse_clip(r)
    for k in ("features", "prior", "positions", "frames"):
        assert np.array_equal(back[k], it[k])
    np.testing.assert_allclose(back["actions"], it["actions"], atol=1e-6)


def _data(root, cache_root, *sets: str) -> TrainData:
    cfg = preset("tiny", ["train.batch_size=4", *sets])
    return TrainData(root, cfg, features=TINY_ENCODER, cache_root=cache_root, epoch_clips=8)


def test_reversed_batches_flip_the_free_clips(tiny_dataset, tiny_feature_cache):  # noqa: F811
    base, rev = (_data(tiny_dataset, tiny_feature_cache, *s) for s in ((), ("train.reverse_fraction=1",)))
    phase = base.cfg.stages()[0]
    plain, flipped_batches = (list(d.train_batches(phase, 0)) for d in (base, rev))
    again = list(_data(tiny_dataset, tiny_feature_cache, "train.reverse_fraction=1").train_batches(phase, 0))
    geo = "z_g" if "z_g" in plain[0] else "prior"
    flipped = 0
    for p, r, a in zip(plain, flipped_batches, again, strict=True):
        assert all(torch.equal(r[k], a[k]) for k in r)  # a function of the seed
        for b in range(len(p["actions"])):
            if torch.equal(r["tokens"][b], p["tokens"][b]):
                assert torch.equal(r["actions"][b], p["actions"][b])
                continue
            flipped += 1
            assert torch.equal(r["tokens"][b], p["tokens"][b].flip(0))
            assert torch.equal(r[geo][b], p[geo][b].flip(0))
            torch.testing.assert_close(r["actions"][b], -p["actions"][b].flip(0), atol=FREE_MOTION, rtol=0)
    assert flipped > 0
    # only the training split is reversed (the tiny dataset has no val split: the train clips stand in)
    rev.datasets["val"] = rev.datasets["train"]
    job = (0, np.arange(len(rev.datasets["train"])))
    got, want = rev._collate("val", job), base._collate("train", job)
    assert all(torch.equal(got[k], want[k]) for k in want)


def test_reverse_fraction_is_a_share():
    with pytest.raises(ValueError, match="reverse_fraction"):
        preset("tiny", ["train.reverse_fraction=1.5"])

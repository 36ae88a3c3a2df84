"""The precision switch (geomamba.precision; train.precision, planning.precision): fp32 is today's
arithmetic bit for bit, bf16 runs and stays close on a tiny model, a device without bf16 falls back to
fp32 with one logged line, and the config validates the field and reads older config.json files."""

import json

import numpy as np
import pytest
import torch
from safetensors import safe_open
from test_train import cfg_small, source

from eval.cem import get_preset, seed_generator, solve
from eval.eval_command import planning_overrides
from eval.wm_adapter import WorldModelPlanning
from geomamba import precision
from geomamba.config import GeoMambaConfig, apply_overrides, config_differences, describe_fields, preset
from geomamba.train import train
from tests.data_factories import planning_observation, tiny_planning_model

torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def _fresh_log(monkeypatch):
    monkeypatch.setattr(precision, "_logged", set())  # each test sees its own "once"


def _unsupported(monkeypatch):
    monkeypatch.setattr(precision, "cpu_bf16_supported", lambda: False)


# --- config ----------------------------------------------------------------------------------------
def test_precision_fields_default_fp32_and_validate():
    for name in ("paper", "cpu", "tiny"):
        cfg = preset(name)
        assert (cfg.train.precision, cfg.planning.precision) == ("fp32", "fp32")
    assert preset("tiny", ["train.precision=bf16", "planning.precision=bf16"]).planning.precision == "bf16"
    for key in ("train.precision", "planning.precision"):
        with pytest.raises(ValueError, match=f"{key}='fp16': expected one of fp32, bf16"):
            preset("tiny", [f"{key}=fp16"])
        assert "bf16" in describe_fields()[key]
    assert planning_overrides(["planning.precision=bf16"]) == ["planning.precision=bf16"]  # goinav eval --set


@pytest.mark.parametrize(("old", "expected"), [(False, "fp32"), (True, "bf16"), (None, "fp32")])
def test_older_config_json_loads(old, expected):
    # config.json files before the switch held train.bf16 (a bool), the older ones neither field
    cfg = preset("tiny")
    d = json.loads(cfg.to_json())
    del d["train"]["precision"], d["planning"]["precision"]
    if old is not None:
        d["train"]["bf16"] = old
    loaded = GeoMambaConfig.from_dict(d)
    assert (loaded.train.precision, loaded.planning.precision) == (expected, "fp32")
    if old is not None:  # what a resume compares (geomamba.train): the old run equals today's config
        assert config_differences(d, apply_overrides(cfg, [f"train.precision={expected}"])) == []


# --- capability and fallback ------------------------------------------------------------------------
def test_fallback_logs_one_line(monkeypatch):
    _unsupported(monkeypatch)
    lines: list[str] = []
    assert precision.resolve("bf16", "cpu", lines.append, "train.precision") == "fp32"
    assert precision.resolve("bf16", "cpu", lines.append, "train.precision") == "fp32"
    assert len(lines) == 1 and "running fp32" in lines[0] and lines[0].startswith("train.precision:")
    assert precision.resolve("fp32", "cpu", lines.append) == "fp32" and len(lines) == 1
    with precision.emulate_bf16():
        assert precision.resolve("bf16", "cpu", lines.append) == "bf16"
    monkeypatch.setattr(precision, "cpu_bf16_supported", lambda: True)
    assert precision.resolve("bf16", "cpu", lines.append, "x") == "bf16" and len(lines) == 1
    with pytest.raises(ValueError, match="expected one of fp32, bf16"):
        precision.resolve("fp16", "cpu")


@pytest.mark.parametrize(("flags", "expected"), [({"avx2", "avx512_bf16"}, True), ({"amx_bf16"}, True),
                                                 ({"avx2", "avx512f"}, False)])  # fmt: skip
def test_cpuinfo_flags_decide_without_torch_probes(monkeypatch, flags, expected):
    monkeypatch.delattr(torch.cpu, "_is_avx512_bf16_supported", raising=False)
    monkeypatch.setattr(precision, "_cpuinfo_flags", lambda: flags)
    assert precision.cpu_bf16_supported() is expected


def test_training_falls_back_to_fp32_bit_for_bit(monkeypatch, tmp_path):
    _unsupported(monkeypatch)
    lines: list[str] = []
    cfg = cfg_small()
    src = source(cfg)
    train(cfg, tmp_path / "a", src, stop_after_steps=2, log=lambda s: None)
    train(cfg_small("train.precision=bf16"), tmp_path / "b", src, stop_after_steps=2, log=lines.append)
    assert [ln for ln in lines if "bf16" in ln] == [
        "train.precision: bf16 asked for, but this cpu has no native AVX-512 BF16 / AMX: running fp32"
    ]
    assert json.loads((tmp_path / "b" / "config.json").read_text())["run_info"]["precision"] == "fp32"
    assert _tensors(tmp_path / "a") == _tensors(tmp_path / "b")


def test_planning_falls_back_to_fp32(monkeypatch, capsys):
    _unsupported(monkeypatch)
    wm = tiny_planning_model(["planning.precision=bf16"])
    assert WorldModelPlanning(wm).precision == "fp32"
    assert WorldModelPlanning(wm).precision == "fp32"
    err = capsys.readouterr().err.splitlines()
    assert err == [
        "planning.precision: bf16 asked for, but this cpu has no native AVX-512 BF16 / AMX: running fp32"
    ]


# --- fp32 is today's arithmetic ---------------------------------------------------------------------
def test_fp32_training_enters_no_autocast(monkeypatch, tmp_path):
    def refuse(*a, **k):
        raise AssertionError("fp32 must not autocast")

    monkeypatch.setattr(torch, "autocast", refuse)
    cfg = cfg_small()
    train(cfg, tmp_path, source(cfg), stop_after_steps=2, log=lambda s: None)
    assert json.loads((tmp_path / "config.json").read_text())["run_info"]["precision"] == "fp32"


def test_fp32_planning_is_the_model_itself():
    wm = tiny_planning_model()
    ad = WorldModelPlanning(wm)
    obs, job = planning_observation()
    z = ad.observation_item(("j", 0), obs, {"block": 0})
    ref_z, _ = wm.encode_obs(torch.as_tensor(obs["rgb"][None]), prior=torch.as_tensor(obs["prior"][None]))
    assert torch.equal(z, ref_z[0])
    acts = torch.rand(1, 5, 8, 2) * 0.2
    ref = wm.rollout(z[None].expand(5, -1), acts[0], use_cache=True)[:, -1]
    assert torch.equal(ad.rollout(z[None], acts)[0], ref)


# --- bf16 runs and stays close ----------------------------------------------------------------------
def test_bf16_training_runs_close_with_fp32_weights(tmp_path):
    cfg = cfg_small()
    src = source(cfg)
    train(cfg, tmp_path / "a", src, stop_after_steps=3, log=lambda s: None)
    with precision.emulate_bf16():
        train(cfg_small("train.precision=bf16"), tmp_path / "b", src, stop_after_steps=3, log=lambda s: None)
    la, lb = _losses(tmp_path / "a"), _losses(tmp_path / "b")
    assert la != lb  # autocast ran: the roundings differ
    assert np.allclose(la, lb, rtol=0.05, atol=0)
    ta = _tensors(tmp_path / "b", raw=True)
    assert {v.dtype for v in ta.values() if v.is_floating_point()} == {torch.float32}  # weights, Adam, EMA
    assert json.loads((tmp_path / "b" / "config.json").read_text())["run_info"]["precision"] == "bf16"


def test_bf16_planning_runs_close_and_returns_fp32():
    wm = tiny_planning_model()
    obs, job = planning_observation()
    out = {}
    for p in ("fp32", "bf16"):
        with precision.emulate_bf16():
            ad = WorldModelPlanning(wm, p)
        assert ad.precision == p
        g = ad.goal_item(("j", 0), job, obs, {})
        z = ad.observation_item(("j", 0), obs, {"block": 0})
        ad.observe_action(("j", 0), [0.1, 0.0])
        z2 = ad.observation_item(("j", 0), obs, {"block": 1})  # through the SSM state kept in between
        assert all(v.dtype == torch.float32 for v in ad._mem[("j", 0)]["state"].values())
        roll = ad.rollout(z2[None], torch.rand(1, 6, 8, 2, generator=torch.Generator().manual_seed(0)) * 0.3)
        res = solve(ad, get_preset("tiny"), [z2], None, [seed_generator(0, "j")], z_goal=g[None])
        out[p] = (g, z, z2, roll, res.action)
        assert all(t.dtype == torch.float32 for t in out[p])
    for a, b in zip(out["fp32"][:4], out["bf16"][:4], strict=True):
        assert not torch.equal(a, b)  # autocast ran
        assert float((a - b).norm() / a.norm()) < 0.05


# --- helpers ----------------------------------------------------------------------------------------
def _tensors(run, raw=False):
    path = next((run / "checkpoints").glob("*_last.safetensors"))
    with safe_open(str(path), framework="pt") as f:
        t = {k: f.get_tensor(k) for k in f.keys()}
    if raw:
        return t
    return {k: v.numpy().tobytes() for k, v in t.items()}


def _losses(run):
    rows = [json.loads(ln) for ln in (run / "metrics.jsonl").read_text().splitlines()]
    return [r["loss"] for r in rows if "loss" in r]

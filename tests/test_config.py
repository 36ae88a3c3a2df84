"""geomamba.config: every field documented (the ``--set`` help), and old run configs still load after
PlanningConfig's unread CEM fields were retired (eval.cem.CEMConfig is the planner's config)."""

import dataclasses
import json

import pytest
from safetensors import safe_open
from safetensors.torch import save_file
from test_train import cfg_small, points, source

from eval import cem
from geomamba import benchmark
from geomamba.config import (
    RUN_CONFIG_MAX_BYTES,
    GeoMambaConfig,
    PlanningConfig,
    config_differences,
    describe_fields,
    field_docs,
    preset,
    read_run_config,
    recorded_config_differences,
)
from geomamba.train import load_model, train

RETIRED_VALUES = {
    "horizon": 8,
    "candidates": 16,
    "elites": 4,
    "iterations": 2,
    "init_std": 0.15,
    "min_std": 0.01,
}


def _leaf_keys(cfg, prefix=""):
    """Dotted keys of every non-section field, walked from the dataclass values themselves."""
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(value):
            yield from _leaf_keys(value, f"{prefix}{f.name}.")
        else:
            yield prefix + f.name


def test_every_field_of_every_config_has_help():
    help_ = describe_fields()
    assert list(help_) == list(_leaf_keys(GeoMambaConfig()))  # every field of every section, once
    assert [k for k, v in help_.items() if not v.strip()] == []
    # The planner's config (eval.cem): its fields are documented the same way.
    docs = field_docs(cem.CEMConfig)
    assert [f.name for f in dataclasses.fields(cem.CEMConfig) if not docs.get(f.name)] == []


def test_help_survives_wrapped_values():
    # The formatter once wrapped long `#:` comments into parentheses and 8 fields lost their help.
    help_ = describe_fields()
    assert "patch grid" in help_["vision.patch_pool"]
    assert "two_stage" in help_["train.curriculum"]
    assert "from-scratch ladder" in help_["train.ladder"]


def test_planning_holds_no_cem_protocol():
    names = {f.name for f in dataclasses.fields(PlanningConfig)}
    assert names == {"max_action", "goal_fusion", "precision", "target"}
    assert not names & set(PlanningConfig.RETIRED)
    # The model-core benchmark times the paper's CEM protocol, which lives in eval.cem.
    paper = cem.PRESETS["paper"]
    assert (benchmark.CEM_CANDIDATES, benchmark.CEM_HORIZON, benchmark.CEM_ITERATIONS) == (
        paper.num_candidates,
        paper.horizon,
        paper.iterations,
    )


def _old_config_dict(cfg: GeoMambaConfig) -> dict:
    """``cfg`` as a config.json written before the retirement (planning carried the CEM fields) and
    before the latent floor and the reversed clips existed (no ``floor``, no ``train.reverse_fraction``:
    their defaults are that build's behaviour)."""
    d = json.loads(cfg.to_json())
    d["planning"] = {**RETIRED_VALUES, **d["planning"]}
    del d["floor"], d["train"]["reverse_fraction"]
    return d


def test_old_config_json_loads_and_compares_equal():
    cfg = preset("tiny")
    old = _old_config_dict(cfg)
    assert GeoMambaConfig.from_dict(old) == cfg
    assert config_differences(old, cfg) == []
    assert config_differences(old, preset("tiny", ["train.stage1_lr=1e-3"])) == ["train.stage1_lr"]
    bad = json.loads(cfg.to_json())
    bad["planning"]["typo"] = 1  # a key no build ever had is still refused
    with pytest.raises(ValueError, match="unknown config keys"):
        GeoMambaConfig.from_dict(bad)


def test_run_started_before_the_retirement_resumes_and_loads(tmp_path):
    cfg = cfg_small()
    src = source(cfg)
    run = tmp_path / "run"
    first = train(
        cfg, run, src, val_batches=src, point_batches=points(cfg), stop_after_steps=2, log=lambda s: None
    )
    assert first["stopped"]
    saved = json.loads((run / "config.json").read_text())
    saved["config"] = _old_config_dict(cfg)
    (run / "config.json").write_text(json.dumps(saved))
    done = train(cfg, run, src, val_batches=src, point_batches=points(cfg), resume=True, log=lambda s: None)
    assert not done["stopped"]
    # A checkpoint's own config (its metadata) written by an older build loads too.
    ckpt = run / "checkpoints" / "variational_last.safetensors"
    with safe_open(str(ckpt), framework="pt") as f:
        meta, tensors = f.metadata(), {k: f.get_tensor(k) for k in f.keys()}
    assert "planning" in json.loads(meta["config"])
    meta["config"] = json.dumps(_old_config_dict(cfg))
    old_ckpt = tmp_path / "old.safetensors"
    save_file(tensors, str(old_ckpt), metadata=meta)
    assert load_model(old_ckpt).cfg == cfg


def test_differing_keys_names_every_leaf_that_differs():
    """geomamba.config.differing_keys: dotted leaves whose values differ, a key only one side has included."""
    from geomamba.config import differing_keys

    a = {"train": {"stage1_lr": 3e-4, "seed": 0}, "dim": 384}
    b = {"train": {"stage1_lr": 1e-4, "seed": 0, "new": None}, "dim": 384}
    assert differing_keys(a, b) == ["train.new", "train.stage1_lr"]
    assert differing_keys(a, a) == []


def test_a_run_folders_config_is_checked_before_use(tmp_path):
    """Run folders travel between labs: a config.json that is not a run config gives one ValueError
    naming the file, on every read path (train --resume, --from, eval, diagnose use this reader)."""
    cfg = preset("tiny")
    run = tmp_path / "run"
    run.mkdir()
    assert read_run_config(run) is None and recorded_config_differences(run, cfg) is None
    path = run / "config.json"
    path.write_text(json.dumps({"config": json.loads(cfg.to_json())}))
    assert read_run_config(run) == {"config": json.loads(cfg.to_json()), "run_info": {}}
    assert recorded_config_differences(run, cfg) == []
    assert recorded_config_differences(run, preset("tiny", ["train.stage1_lr=1e-3"])) == ["train.stage1_lr"]
    outside = tmp_path / "elsewhere.json"
    outside.write_text(path.read_text())
    bad = {
        "not JSON": b"{config",
        "not UTF-8": b"\xff\xfe",
        "a list": b"[1, 2]",
        "no config object": json.dumps({"config": [1]}).encode(),
        "run_info not an object": json.dumps({"config": {}, "run_info": "x"}).encode(),
        "too large": b" " * (RUN_CONFIG_MAX_BYTES + 1),
    }
    for why, body in bad.items():
        path.write_bytes(body)
        with pytest.raises(ValueError, match="config.json") as err:
            read_run_config(run)
        assert "\n" not in str(err.value), why
    path.unlink()
    path.symlink_to(outside)  # a link may lead outside the run
    with pytest.raises(ValueError, match="not a regular file"):
        read_run_config(run)
    path.unlink()
    unknown = json.loads(cfg.to_json())
    unknown["train"]["typo"] = 1
    path.write_text(json.dumps({"config": unknown}))
    with pytest.raises(ValueError, match="this build can read"):
        recorded_config_differences(run, cfg)

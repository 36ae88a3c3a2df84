"""`goinav eval --checkpoint RUN` plans with the encoder the run was trained on (issue 6, A.2.6).

A run trained on a registered encoder's feature cache (here the weight-free ``pixelpool-384``) must
see the same tokens at planning time; a run whose recorded encoder hash no longer matches is refused.
"""

from __future__ import annotations

import json
from pathlib import Path

import pyarrow.parquet as pq
import pytest
import torch
from typer.testing import CliRunner

from goinav_cli import app
from tests.data_factories import TINY_ENCODER, tiny_dataset, tiny_feature_cache  # noqa: F401  (session fixtures)

torch.set_num_threads(1)
ENCODER = TINY_ENCODER


@pytest.fixture(scope="module")
def trained_run(tiny_dataset, tiny_feature_cache, tmp_path_factory):  # noqa: F811
    cache = tiny_feature_cache
    out = tmp_path_factory.mktemp("runs") / "tiny"
    args = ["train", "--dataset", tiny_dataset, "--preset", "tiny", "--out", out, "--features", ENCODER,
            "--cache-root", cache, "--threads", "1", "--no-progress", "--epoch-clips", "2",
            "--set", "train.batch_size=2", "--set", "train.stage1_epochs=1", "--set", "train.stage2_epochs=1"]  # fmt: skip
    res = CliRunner().invoke(app, [str(a) for a in args], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    return out


def test_checkpoint_plans_with_its_training_encoder(trained_run, tiny_dataset, tmp_path):  # noqa: F811
    from eval.eval_command import load_world_model

    wm, ckpt = load_world_model(trained_run, "cpu")
    assert ckpt.parent == trained_run / "checkpoints"
    assert wm.vision.encoder_id == ENCODER

    out = tmp_path / "results" / "tiny"
    args = ["eval", "--checkpoint", trained_run, "--dataset", tiny_dataset, "--limit", "1", "--seeds", "42",
            "--planner-preset", "tiny", "--threads", "1", "--no-progress", "--out", out]  # fmt: skip
    res = CliRunner().invoke(app, [str(a) for a in args], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    rows = pq.read_table(out / "rollouts.parquet").to_pylist()
    assert len(rows) == 1 and rows[0]["seed"] == 42
    assert len(rows[0]["positions"]) >= 2  # the start and at least one executed block
    run = json.loads((out / "run.json").read_text())
    assert run["seeds"] == [42]
    # the run folder as given, and the checkpoint file it resolved to (a recipe's stage, eval/recipes.py)
    assert run["checkpoint"] == str(trained_run) and run["checkpoint_file"] == str(ckpt)
    assert run["model_config"]["train"]["seed"] == 0


def test_changed_encoder_weights_are_refused(trained_run, tmp_path):
    import shutil

    from eval.eval_command import CheckpointError, load_world_model

    copy = tmp_path / "run"
    shutil.copytree(trained_run, copy)
    cfg = json.loads((copy / "config.json").read_text())
    cfg["run_info"]["encoder"]["weights_sha256"] = "0" * 64
    (copy / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match="trained with 000000000000"):
        load_world_model(copy, "cpu")


@pytest.mark.parametrize(
    "corrupt, reason",
    [
        (lambda d: d.update(run_info=[1]), "run_info is not an object"),
        (lambda d: d["run_info"].update(encoder="pixelpool"), "encoder is not an object"),
        (lambda d: d.update(config=None), "no config object"),
    ],
)
def test_a_malformed_run_config_is_one_line(trained_run, tiny_dataset, tmp_path, corrupt, reason):  # noqa: F811
    """goinav eval reads the run's config.json (its encoder) through the checked reader: one line,
    exit 2, nothing written."""
    import shutil

    copy = tmp_path / "run"
    shutil.copytree(trained_run, copy)
    cfg = json.loads((copy / "config.json").read_text())
    corrupt(cfg)
    (copy / "config.json").write_text(json.dumps(cfg))
    out = tmp_path / "results"
    args = ["eval", "--checkpoint", copy, "--dataset", tiny_dataset, "--limit", "1", "--seeds", "42",
            "--planner-preset", "tiny", "--threads", "1", "--no-progress", "--out", out]  # fmt: skip
    res = CliRunner().invoke(app, [str(a) for a in args])
    assert res.exit_code == 2, res.output
    assert reason in res.output and len(res.output.strip().splitlines()) == 1, res.output
    assert not out.exists()


def test_malformed_checkpoint_metadata_is_refused(trained_run, tmp_path):
    """A checkpoint whose metadata fields are JSON but not objects is refused with CheckpointError."""
    from safetensors import safe_open
    from safetensors.torch import save_file

    from eval.eval_command import CheckpointError, load_world_model

    src = trained_run / "checkpoints" / "aligned_last.safetensors"
    with safe_open(str(src), framework="pt") as f:
        meta = dict(f.metadata())
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    for key in ("config", "position"):
        bad = tmp_path / f"bad-{key}.safetensors"
        save_file(tensors, str(bad), metadata={**meta, key: "[1, 2]"})
        with pytest.raises(CheckpointError, match=f"{key} is not a JSON object"):
            load_world_model(bad, "cpu")
    # a run folder: choosing its newest checkpoint reads the same checked position
    import shutil

    run = tmp_path / "run"
    shutil.copytree(trained_run, run)
    save_file(
        tensors,
        str(run / "checkpoints" / "variational_last.safetensors"),
        metadata={**meta, "position": "[1]"},
    )
    with pytest.raises(CheckpointError, match="position is not a JSON object"):
        load_world_model(run, "cpu")


def test_a_resume_over_another_newest_checkpoint_is_refused(trained_run, tiny_dataset, tmp_path):  # noqa: F811
    """run.json records the file a run folder resolved to: when the folder's newest *_last is another
    file by the time of --resume (training went on), the resumed rollouts would mix two models."""
    import shutil

    run = tmp_path / "run"
    shutil.copytree(trained_run, run)
    out = tmp_path / "results" / "r"
    args = ["eval", "--checkpoint", run, "--dataset", tiny_dataset, "--limit", "1", "--seeds", "42",
            "--planner-preset", "tiny", "--threads", "1", "--no-progress", "--out", out]  # fmt: skip
    assert CliRunner().invoke(app, [str(a) for a in args], catch_exceptions=False).exit_code == 0
    first = json.loads((out / "run.json").read_text())["checkpoint_file"]
    Path(first).unlink()  # the newest *_last is now the other phase's
    res = CliRunner().invoke(app, [str(a) for a in [*args, "--resume"]])
    assert res.exit_code == 2, res.output
    assert "checkpoint_file differs" in res.output and len(res.output.strip().splitlines()) == 1

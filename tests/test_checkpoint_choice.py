"""`goinav score --by checkpoint` (eval/checkpoint_choice.py): the training order of checkpoint names,
the choice (highest SR, the earliest among equals) on synthetic runs whose SRs are known, and what is
left out: reference policies, candidates on other episodes, one checkpoint under two names; the
picture."""

from __future__ import annotations

import csv
import json
import random

import pytest
from score_factories import synthetic_job, trained_run, write_suite
from typer.testing import CliRunner

from eval.checkpoint_choice import CHOICE_COLUMNS, Candidate, choose, training_order
from goinav_cli import app


def test_training_order_golden():
    names = ["variational_last", "aligned_best", "aligned_epoch10", "aligned_average", "aligned_last",
             "ladder1_epoch0", "aligned_epoch2", "swa_mix", "variational_epoch0", "ladder0_last"]  # fmt: skip
    want = ["aligned_epoch2", "aligned_epoch10", "aligned_last", "aligned_average", "aligned_best",
            "ladder0_last", "ladder1_epoch0", "variational_epoch0", "variational_last", "swa_mix"]  # fmt: skip
    assert sorted(names, key=training_order) == want


def test_choose_is_the_first_highest():
    rng = random.Random(0)
    for _ in range(200):
        srs = [rng.choice([0.0, 12.5, 25.0, 50.0]) for _ in range(rng.randint(1, 6))]
        cands = [Candidate(f"r{i}", f"aligned_epoch{i}", "", 8, sr, 0.0) for i, sr in enumerate(srs)]
        assert choose(cands) == srs.index(max(srs))


@pytest.fixture
def jobs_suite(tmp_path):
    jobs = [synthetic_job(90 + i, geometry="shuffled_physical_barrier") for i in range(4)]
    suite = tmp_path / "data" / "suite.parquet"
    write_suite(suite, jobs)
    return jobs, suite


def _ckpt(seed: int, stage: str) -> str:
    return f"runs/wm-s{seed}/checkpoints/{stage}.safetensors"


def _csv(path):
    return list(csv.DictReader(path.read_text().splitlines()))


def test_by_checkpoint_chooses_per_training_run(jobs_suite, tmp_path):
    jobs, suite = jobs_suite
    ids = [j["job_id"] for j in jobs]
    res = tmp_path / "results"
    # training seed 0: epoch 4 and aligned_last reach 3 of 4 jobs (a tie: the earlier, epoch 4, is chosen)
    for stage, n in [
        ("variational_last", 2),
        ("aligned_last", 3),
        ("aligned_epoch3", 1),
        ("aligned_epoch4", 3),
    ]:
        trained_run(res / f"s0-{stage}", f"wm-s0-{stage}", suite, jobs, set(ids[:n]), 0,
                    checkpoint_file=_ckpt(0, stage))  # fmt: skip
    # training seed 1: the finetune alone is best
    for stage, n in [("aligned_epoch4", 1), ("variational_last", 4)]:
        trained_run(res / f"s1-{stage}", f"wm-s1-{stage}", suite, jobs, set(ids[:n]), 1,
                    checkpoint_file=_ckpt(1, stage))  # fmt: skip
    out = CliRunner().invoke(app, ["score", str(res), "--by", "checkpoint"])
    assert out.exit_code == 0, out.output
    rows = _csv(res / "scores_by_checkpoint.csv")
    assert list(rows[0]) == list(CHOICE_COLUMNS)
    got = [
        (r["training_run"], r["training_seed"], r["checkpoint_stage"], float(r["sr"]), r["chosen"])
        for r in rows
    ]
    assert got == [
        ("wm-s0-*", "0", "aligned_epoch3", 25.0, "false"),
        ("wm-s0-*", "0", "aligned_epoch4", 75.0, "true"),
        ("wm-s0-*", "0", "aligned_last", 75.0, "false"),
        ("wm-s0-*", "0", "variational_last", 50.0, "false"),
        ("wm-s1-*", "1", "aligned_epoch4", 25.0, "false"),
        ("wm-s1-*", "1", "variational_last", 100.0, "true"),
    ]
    assert {r["episodes"] for r in rows} == {"8"}  # 4 jobs x seeds 42 and 43
    chosen = [r["checkpoint"] for r in rows if r["chosen"] == "true"]
    assert chosen == [_ckpt(0, "aligned_epoch4"), _ckpt(1, "variational_last")]
    md = (res / "scores.md").read_text()
    assert "## By checkpoint" in md
    assert f"`wm-s0-*` (training seed 0): chosen `{_ckpt(0, 'aligned_epoch4')}`" in md
    assert "By checkpoint" in out.output
    png = (res / "checkpoint_choice.png").read_bytes()
    assert png.startswith(b"\x89PNG\r\n\x1a\n") and len(png) > 5000


def test_by_checkpoint_leaves_out_what_it_cannot_compare(jobs_suite, tmp_path):
    jobs, suite = jobs_suite
    ids = [j["job_id"] for j in jobs]
    res = tmp_path / "results"
    # seed 0: its candidates played different jobs
    trained_run(
        res / "a", "wm-s0-e4", suite, jobs, set(ids[:1]), 0, checkpoint_file=_ckpt(0, "aligned_epoch4")
    )
    trained_run(res / "b", "wm-s0-e5", suite, jobs, set(ids[:1]), 0, checkpoint_file=_ckpt(0, "aligned_epoch5"),
                plays=set(ids[:3]))  # fmt: skip
    # seed 1: one checkpoint under two names
    trained_run(
        res / "c", "wm-s1-x", suite, jobs, set(ids[:1]), 1, checkpoint_file=_ckpt(1, "aligned_epoch4")
    )
    trained_run(
        res / "d", "wm-s1-y", suite, jobs, set(ids[:1]), 1, checkpoint_file=_ckpt(1, "aligned_epoch4")
    )
    # seed 2, another planner: two training runs of one candidate each, not one of two
    trained_run(
        res / "e", "wm-s2-h4", suite, jobs, set(ids[:2]), 2, checkpoint_file=_ckpt(2, "aligned_epoch4")
    )
    f = trained_run(
        res / "f", "wm-s2-h8", suite, jobs, set(ids[:3]), 2, checkpoint_file=_ckpt(2, "aligned_epoch5")
    )
    meta = json.loads((f / "run.json").read_text())
    meta["planner"] = {**meta["planner"], "horizon": 8}
    (f / "run.json").write_text(json.dumps(meta))
    out = CliRunner().invoke(app, ["score", str(res), "--by", "checkpoint", "--partial"])
    assert out.exit_code == 0, out.output
    text = " ".join(out.output.split())
    assert "wm-s0-e*: its checkpoints played different episodes (8, 6): left out" in text
    assert (
        "wm-s1-x, wm-s1-y agree but for their names and share checkpoint(s) aligned_epoch4: left out" in text
    )
    rows = _csv(res / "scores_by_checkpoint.csv")
    assert (res / "checkpoint_choice.png").exists()
    assert [(r["training_run"], r["checkpoint_stage"], r["chosen"]) for r in rows] == [
        ("wm-s2-h4", "aligned_epoch4", "true"),
        ("wm-s2-h8", "aligned_epoch5", "true"),
    ]


def test_no_training_run_no_picture(jobs_suite, tmp_path):
    jobs, suite = jobs_suite
    res = tmp_path / "results"
    trained_run(res / "a", "ref", suite, jobs, set(), 0)
    meta = json.loads((res / "a" / "run.json").read_text())
    del meta["model_config"]["train"]
    (res / "a" / "run.json").write_text(json.dumps(meta))
    out = CliRunner().invoke(app, ["score", str(res), "--by", "checkpoint"])
    assert out.exit_code == 0, out.output
    assert "ref record no training seed (no training run)" in " ".join(out.output.split())
    assert not (res / "checkpoint_choice.png").exists()
    assert _csv(res / "scores_by_checkpoint.csv") == []

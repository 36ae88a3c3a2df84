"""`goinav score`: outputs, --json purity, --by condition, --partial, --plots, and every bad input
(exit 2, one line per problem naming the file, nothing written)."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from score_factories import (
    ROLLOUT_SCHEMA,
    make_run,
    rollouts_table,
    synthetic_job,
    synthetic_rollout_rows,
    with_format,
    write_suite,
)
from typer.testing import CliRunner

from goinav_cli import app

SEEDS = (42, 43, 44)
OUTPUTS = ("scores.md", "scores.csv", "scores.json")


def _jobs():
    return [
        synthetic_job(90, aligned_variant="canonical"),
        synthetic_job(91, aligned_variant="matched_static_obstacle"),
        synthetic_job(92, geometry="shuffled_physical_barrier"),
        synthetic_job(93, deformable=True, noise="gaussian"),
        synthetic_job(94, geometry="surprise_dynamic_obstacle", deformable=True, noise="occlusion"),
        synthetic_job(95, noise="distortion"),
    ]


@pytest.fixture
def results(tmp_path) -> Path:
    """results/ with two runs over a 6-job suite; run-b carries costs and records the dataset root."""
    jobs = _jobs()
    write_suite(tmp_path / "data" / "suite.parquet", jobs)
    rows = synthetic_rollout_rows(jobs, SEEDS)
    make_run(tmp_path / "results" / "run-a", "run-a", tmp_path / "data" / "suite.parquet", rows, SEEDS)
    costs = {
        "latency_ms_median": 200.1,
        "latency_ms_p95": 203.8,
        "gflops_per_action": 299.4,
        "params_loaded": 43410000,
        "model_evals_per_action": 10240,
        "peak_mem_mb": 310.7,
    }
    make_run(
        tmp_path / "results" / "run-b",
        "run-b",
        tmp_path / "data" / "suite.parquet",
        rows[::-1],
        SEEDS,
        costs=costs,
        suite_key="dataset",
    )
    return tmp_path / "results"


def invoke(*args):
    return CliRunner().invoke(app, ["score", *map(str, args)])


def _written(d: Path) -> list[str]:
    return sorted(p.name for p in d.iterdir() if p.name.startswith("scores") or p.name == "plots")


def test_score_writes_tables(results):
    res = invoke(results)
    assert res.exit_code == 0, res.output
    assert _written(results) == sorted(OUTPUTS)
    assert "run-a" in res.stdout and "run-b" in res.stdout and "±" in res.stdout
    md = (results / "scores.md").read_text()
    assert "| Method | Aligned SR | Aligned SoftSPL | Inconsistent SR" in md
    assert "Median latency (ms)" in md and "43.41M" in md
    csv = (results / "scores.csv").read_text().splitlines()
    assert csv[0].startswith("run,suite_sha256,seeds,jobs_scored,jobs_in_suite,aligned_sr,aligned_sr_std")
    assert "latency_ms_median" in csv[0] and len(csv) == 3
    doc = json.loads((results / "scores.json").read_text())
    assert set(doc["runs"]) == {"run-a", "run-b"}
    # The same rollouts in another row order score identically.
    assert doc["runs"]["run-a"] == doc["runs"]["run-b"]


def test_json_stdout_is_only_the_contract_json(results):
    res = invoke(results, "--json")
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)  # the whole of stdout is one JSON document
    assert doc == json.loads((results / "scores.json").read_text())
    grp = doc["runs"]["run-a"]["groups"]
    assert grp["aligned"]["jobs"] == 2 and grp["inconsistent"]["jobs"] == 4
    assert grp["geometry"]["jobs"] == 2 and grp["deformation"]["jobs"] == 2
    assert grp["noise"]["jobs"] == 3 and grp["multi_factor"]["jobs"] == 2
    assert set(doc["runs"]["run-a"]["jobs"][_jobs()[0]["job_id"]]) == {"42", "43", "44"}


def test_json_bytes_are_deterministic(results):
    a = invoke(results, "--json").stdout
    b = invoke(results, "--json").stdout
    assert a == b


def test_by_condition(results):
    res = invoke(results, "--by", "condition")
    assert res.exit_code == 0, res.output
    rows = (results / "scores_by_condition.csv").read_text().splitlines()
    assert rows[0] == (
        "run,condition,group,factors,jobs,sr,sr_std,softspl,softspl_std,crossing,crossing_std,crossing_jobs,"
        "receded,receded_std,near_miss,near_miss_std"
    )
    assert len(rows) == 1 + 2 * 6
    assert rows[1].startswith("run-a,aligned-canonical,aligned,0,1,")
    # The crossing rate is over a condition's deformable jobs: empty (null) for the others.
    head = rows[0].split(",")
    crossing = [head.index(c) for c in ("crossing", "crossing_std", "crossing_jobs")]
    assert [rows[1].split(",")[i] for i in crossing] == ["", "", "0"]
    curtain = next(r for r in rows if ",deformable+gaussian," in r).split(",")
    assert curtain[crossing[2]] == "1" and curtain[crossing[0]] != ""
    assert all(r.split(",")[head.index("receded")] != "" for r in rows[1:])  # every start reachable
    assert "surprise_dynamic_obstacle+deformable+occlusion" in (results / "scores.md").read_text()
    assert invoke(results, "--by", "layout").exit_code == 2


def test_single_run_folder_and_suite_override(results, tmp_path):
    res = invoke(results / "run-a")
    assert res.exit_code == 0, res.output
    assert _written(results / "run-a") == sorted(OUTPUTS)
    assert list(json.loads((results / "run-a" / "scores.json").read_text())["runs"]) == ["run-a"]
    # --suite overrides run.json (here pointing at a copy of the same bytes).
    shutil.copy(tmp_path / "data" / "suite.parquet", tmp_path / "copy.parquet")
    meta = json.loads((results / "run-a" / "run.json").read_text())
    meta["suite"] = "/nonexistent/suite.parquet"
    (results / "run-a" / "run.json").write_text(json.dumps(meta))
    assert invoke(results / "run-a").exit_code == 2
    assert invoke(results / "run-a", "--suite", tmp_path / "copy.parquet").exit_code == 0


def test_partial_scores_what_is_there(results, tmp_path):
    t = pq.read_table(results / "run-a" / "rollouts.parquet")
    keep = [j != _jobs()[5]["job_id"] for j in t.column("job_id").to_pylist()]
    pq.write_table(with_format(t.filter(pa.array(keep))), results / "run-a" / "rollouts.parquet")
    res = invoke(results)
    assert res.exit_code == 2
    assert "run-a/rollouts.parquet: 1 of 6 suite jobs have no rollouts" in res.stderr
    assert _written(results) == []
    res = invoke(results, "--partial", "--json")
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert doc["runs"]["run-a"]["groups"]["noise"]["jobs"] == 2
    assert doc["runs"]["run-b"]["groups"]["noise"]["jobs"] == 3
    assert "5/6" in (results / "scores.md").read_text()


def test_plots(results):
    res = invoke(results, "--plots")
    assert res.exit_code == 0, res.output
    pngs = sorted((results / "plots").glob("*.png"))
    assert len(pngs) == 6
    assert pngs[0].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    index = (results / "plots" / "index.html").read_text()
    assert index.count("<img ") == 6 and "run-a" in index
    assert (results / "plots" / "index.md").is_file()


# ---------------------------------------------------------------------------------- bad input


def _rewrite(results: Path, run: str, table: pa.Table) -> Path:
    path = results / run / "rollouts.parquet"
    pq.write_table(with_format(table), path)
    return path


def _table(results: Path, run: str = "run-a") -> pa.Table:
    return pq.read_table(results / run / "rollouts.parquet")


def _set_positions(table: pa.Table, row: int, value) -> pa.Table:
    pos = table.column("positions").to_pylist()
    pos[row][1] = value
    return table.set_column(
        table.schema.get_field_index("positions"),
        "positions",
        pa.array(pos, type=ROLLOUT_SCHEMA.field("positions").type),
    )


def _expect_failure(results: Path, *needles: str, args=()):
    res = invoke(results, *args)
    assert res.exit_code == 2, res.output
    lines = res.stderr.strip().splitlines()
    for needle in needles:
        assert any(needle in line for line in lines), (needle, lines)
    assert res.stdout == ""
    assert _written(results) == []
    return lines


def test_missing_and_mistyped_columns(results):
    t = _table(results)
    p = _rewrite(results, "run-a", t.drop_columns(["success"]))
    _expect_failure(results, f"{p}: missing column 'success'")
    p = _rewrite(results, "run-a", t.set_column(1, "seed", t.column("seed").cast(pa.string())))
    _expect_failure(results, f"{p}: column 'seed' has type string, expected int64")


@pytest.mark.parametrize("value", [[float("nan"), 0.0], [0.0, float("inf")]])
def test_nan_or_infinite_positions(results, value):
    p = _rewrite(results, "run-a", _set_positions(_table(results), 4, value))
    _expect_failure(results, f"{p}: NaN or infinite positions in 1 rollouts")


def test_positions_outside_the_room(results):
    p = _rewrite(results, "run-a", _set_positions(_table(results), 0, [4.2, 0.0]))
    _expect_failure(results, f"{p}: positions outside the room")


def test_duplicate_rows(results):
    t = _table(results)
    p = _rewrite(results, "run-a", pa.concat_tables([t, t.slice(0, 1)]))
    _expect_failure(results, f"{p}: duplicate (job_id, seed) rows")


def test_unknown_job(results):
    rows = [("no-such-job", s, [[0.0, -1.0], [0.0, -0.8]], False) for s in SEEDS]
    p = _rewrite(results, "run-a", pa.concat_tables([_table(results), rollouts_table(rows)]))
    _expect_failure(results, f"{p}: job_id not in the suite", "no-such-job")


def test_suite_hash_mismatch(results):
    path = results / "run-b" / "run.json"
    meta = json.loads(path.read_text())
    meta["suite_sha256"] = hashlib.sha256(b"another suite").hexdigest()
    path.write_text(json.dumps(meta))
    _expect_failure(results, f"{path}: suite_sha256 {meta['suite_sha256']} does not match")


def test_different_seed_sets(results):
    t = _table(results)
    drop = (np.array(t.column("seed").to_pylist()) == 44) & (
        np.array(t.column("job_id").to_pylist()) == _jobs()[0]["job_id"]
    )
    p = _rewrite(results, "run-a", t.filter(pa.array(~drop)))
    _expect_failure(results, f"{p}: jobs have different seed sets")


def test_seeds_differ_from_run_json(results):
    path = results / "run-a" / "run.json"
    meta = json.loads(path.read_text())
    meta["seeds"] = [1, 2, 3]
    path.write_text(json.dumps(meta))
    _expect_failure(results, "rollout seeds [42, 43, 44] differ from run.json seeds [1, 2, 3]")


def test_missing_run_json(results):
    (results / "run-a" / "run.json").unlink()
    _expect_failure(results, f"{results / 'run-a' / 'run.json'}: missing run.json")


def test_no_runs_at_all(tmp_path):
    (tmp_path / "empty").mkdir()
    res = invoke(tmp_path / "empty")
    assert res.exit_code == 2 and "no run.json found" in res.stderr
    res = invoke(tmp_path / "nowhere")
    assert res.exit_code == 2 and "no such file or directory" in res.stderr


def test_bad_run_json_and_bad_suite(results, tmp_path):
    (results / "run-a" / "run.json").write_text("{not json")
    _expect_failure(results, f"{results / 'run-a' / 'run.json'}: not valid JSON")
    make_run(results / "run-a", "run-a", tmp_path / "data" / "suite.parquet", _table(results, "run-b"), SEEDS)
    # A suite whose boxes are mistyped: the suite file is named in the problem.
    t = pq.read_table(tmp_path / "data" / "suite.parquet")
    t = t.set_column(t.schema.get_field_index("map_boxes"), "map_boxes", pa.array([["x"]] * t.num_rows))
    pq.write_table(t, tmp_path / "data" / "suite.parquet")
    _expect_failure(
        results,
        f"{tmp_path / 'data' / 'suite.parquet'}: column 'map_boxes' has type",
        args=("--suite", tmp_path / "data" / "suite.parquet"),
    )


def test_several_problems_one_line_each(results):
    t = _table(results)
    _rewrite(results, "run-a", pa.concat_tables([t, t.slice(0, 1)]))
    _rewrite(results, "run-b", _set_positions(_table(results, "run-b"), 2, [float("nan"), 1.0]))
    lines = _expect_failure(results, "run-a/rollouts.parquet: duplicate", "run-b/rollouts.parquet: NaN")
    assert len(lines) == 2


def test_empty_rollouts(results):
    p = _rewrite(results, "run-a", rollouts_table([]))
    _expect_failure(results, f"{p}: no rollouts")


def test_json_identical_in_a_second_process(results):
    import subprocess
    import sys

    code = (
        "import sys; from goinav_cli import app; sys.argv = ['goinav', 'score', sys.argv[1], '--json']; app()"
    )
    out = subprocess.run(
        [sys.executable, "-c", code, str(results)], capture_output=True, text=True, check=True
    )
    assert out.stdout == invoke(results, "--json").stdout


def test_suite_condition_column_must_agree(results, tmp_path):
    suite = tmp_path / "data" / "suite.parquet"
    t = pq.read_table(suite)
    names = ["aligned-canonical"] * t.num_rows  # wrong for all but the first job
    pq.write_table(t.append_column("condition", pa.array(names)), suite)
    _expect_failure(results, f"{suite}: column 'condition' disagrees", args=("--suite", suite))


def test_polars_written_rollouts_with_categorical_ids(results):
    # A lab writing rollouts with polars (large_list positions, categorical job ids) scores the same.
    import polars as pl

    before = invoke(results, "--json").stdout
    df = pl.from_arrow(_table(results)).with_columns(pl.col("job_id").cast(pl.Categorical))
    df.write_parquet(results / "run-a" / "rollouts.parquet", metadata={"format": "goinav-rollouts/1"})
    assert (
        pq.read_schema(results / "run-a" / "rollouts.parquet").field("positions").type
        != ROLLOUT_SCHEMA.field("positions").type
    )
    for p in results.glob("scores*"):
        p.unlink()
    res = invoke(results, "--json")
    assert res.exit_code == 0, res.output
    assert res.stdout == before


# ------------------------------------------------------------------------- where the suite is


def _meta(run_dir: Path, **changes) -> None:
    meta = json.loads((run_dir / "run.json").read_text())
    meta.update(changes)
    for k in [k for k, v in changes.items() if v is None]:
        del meta[k]
    (run_dir / "run.json").write_text(json.dumps(meta))


def test_suite_found_relative_to_the_run_folder(results, tmp_path, monkeypatch):
    # The tree moved: the recorded absolute path is gone, the path relative to the run folder holds.
    _meta(results / "run-a", suite="/moved/away/suite.parquet", suite_from_run="../../data/suite.parquet")
    monkeypatch.chdir(tmp_path / "data")  # from any folder
    res = invoke(results / "run-a", "--json")
    assert res.exit_code == 0, res.output


def test_old_relative_suite_path_still_works_where_it_did(results, tmp_path, monkeypatch):
    # Runs written before issue 17 recorded the suite relative to where `goinav eval` ran.
    _meta(results / "run-a", suite="data/suite.parquet")
    monkeypatch.chdir(tmp_path)
    assert invoke(results / "run-a").exit_code == 0
    monkeypatch.chdir(results)
    res = invoke(results / "run-a")
    assert res.exit_code == 2 and "no suite file at" in res.stderr and "pass --suite FILE" in res.stderr
    assert invoke(results / "run-a", "--suite", tmp_path / "data" / "suite.parquet").exit_code == 0


def test_the_candidate_with_the_recorded_hash_wins(results, tmp_path):
    # Another suite at the first place looked: the lookup goes on to the one whose sha256 matches.
    other = tmp_path / "other" / "suite.parquet"
    write_suite(other, _jobs()[:2])
    _meta(results / "run-a", suite=str(other), suite_from_run="../../data/suite.parquet")
    assert invoke(results / "run-a").exit_code == 0
    _meta(results / "run-a", suite_from_run=None)
    res = invoke(results / "run-a")
    assert res.exit_code == 2
    assert res.stderr.strip().endswith(
        f"does not match {other} (sha256 {hashlib.sha256(other.read_bytes()).hexdigest()})"
    )


# ------------------------------------------------------------------------- the terminal table

SCORE = r"\d+\.\d\d ± \d+\.\d\d"


def _render(results: Path, width: int, wide: bool = False, by: str | None = None) -> str:
    import io
    import re

    from eval.report import ending_rows, print_rich, table_rows
    from eval.score import score_directory

    report = score_directory(results)
    buf = io.StringIO()
    print_rich(report, by == "condition", buf, width=width, wide=wide)
    out = buf.getvalue()
    assert "…" not in out
    if not wide:
        assert max(len(line) for line in out.splitlines()) <= width
    # Every number shown is whole: each printed "mean ± sd" is one of the table's cells.
    header, rows = table_rows(report)
    cells = {c for r in rows + ending_rows(report)[1] for c in r[1:]}
    if by == "condition":
        from eval.report import condition_table

        cells |= {c for r in condition_table(report)[1] for c in r[2:]}
    assert set(re.findall(SCORE, out)) <= cells
    return out


def _shown(out: str, results: Path, group: str) -> bool:
    from eval.report import GROUP_LABELS, fmt_pm
    from eval.score import score_directory

    runs = score_directory(results).runs
    label = GROUP_LABELS[group].split()[0]
    table = out.split("Not shown")[0]  # the hint names the hidden groups
    return label in table and all(fmt_pm(r.groups[group].sr, r.groups[group].sr_std) in out for r in runs)


def test_table_at_80_columns_shows_the_headline_and_says_how_to_see_the_rest(results):
    _meta(results / "run-a", name="geomamba-paper-cem-seed-sweep-with-a-long-name")
    out = _render(results, 80)
    assert "Method" in out and _shown(out, results, "aligned") and _shown(out, results, "inconsistent")
    assert out.count("SoftSPL") >= 2
    assert not _shown(out, results, "multi_factor")
    assert "`--wide`" in out and "`--by" in out and "scores.md" in out and "scores.csv" in out
    # The long name folds onto several lines, whole: no character is lost.
    assert "geomamba-paper-cem-seed-sweep-with-a-long-name" in "".join(
        line.split("│")[0].strip() for line in out.splitlines() if "│" in line
    )


def test_table_at_200_columns_shows_every_group(results):
    out = _render(results, 200)
    assert all(
        _shown(out, results, g)
        for g in ("aligned", "inconsistent", "geometry", "deformation", "noise", "multi_factor")
    )
    assert "Median latency" in out and "43.41M" in out


def test_wide_shows_everything_at_any_width(results):
    out = _render(results, 80, wide=True)
    assert all(_shown(out, results, g) for g in ("geometry", "multi_factor"))
    assert "Peak memory" in out and "Not shown" not in out


def test_conditions_fit_80_columns_one_table_per_run(results):
    out = _render(results, 80, by="condition")
    assert "By condition: run-a" in out and "By condition: run-b" in out
    wide = _render(results, 200, by="condition")  # side by side where they fit
    assert "By condition" in wide and "By condition:" not in wide


def test_wide_option_on_the_command_line(results):
    res = invoke(results, "--wide")
    assert res.exit_code == 0, res.output
    assert "Multi-factor" in res.stdout and "…" not in res.stdout

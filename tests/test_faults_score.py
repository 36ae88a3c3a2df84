"""Fault injection for `goinav score` and the writes of `goinav eval` (issue 17, points 2 and 3).

Every fault is injected into a sound results tree (two runs over a six-job suite) and must be refused
in one line naming the file, exit 2, nothing on stdout and nothing written. ``HELD`` were refused
before issue 17 and stay refused; ``NEW`` were accepted before it (format tags, negative seeds, a
moved start, ``blocks`` against the positions, files and run folders outside DIR). A write that
fails (full disk, no permission: an injected OSError) is one line ``goinav <verb>: <reason> writing
<path>``, exit 1, and leaves no temporary and no half set of score files.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from score_factories import (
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


def _jobs():
    return [
        synthetic_job(90, aligned_variant="canonical"),
        synthetic_job(91, aligned_variant="matched_static_obstacle"),
        synthetic_job(92, geometry="shuffled_physical_barrier"),
        synthetic_job(93, deformable=True, noise="gaussian"),
        synthetic_job(95, noise="distortion"),
    ]


@dataclass
class Tree:
    """A sound results tree: ``results/run-a`` (records the suite file) and ``results/run-b``
    (records the dataset root), both over ``data/suite.parquet``; ``outside`` lies beside DIR."""

    results: Path
    suite: Path
    outside: Path

    def run(self, name: str = "run-a") -> Path:
        return self.results / name

    def meta(self, name: str = "run-a") -> dict:
        return json.loads((self.run(name) / "run.json").read_text())

    def set_meta(self, run: str = "run-a", /, **changes) -> Path:
        meta = self.meta(run)
        for k, v in changes.items():
            if v is DROP:
                meta.pop(k, None)
            else:
                meta[k] = v
        path = self.run(run) / "run.json"
        path.write_text(json.dumps(meta))
        return path

    def table(self, name: str = "run-a") -> pa.Table:
        return pq.read_table(self.run(name) / "rollouts.parquet")

    def write(self, table: pa.Table, name: str = "run-a", tag: str | None = "goinav-rollouts/1") -> Path:
        path = self.run(name) / "rollouts.parquet"
        pq.write_table(with_format(table, tag), path)
        return path

    def set_column(self, column: str, values, type_=None, name: str = "run-a") -> Path:
        t = self.table(name)
        arr = pa.array(values, type=type_ or t.schema.field(column).type)
        i = t.schema.get_field_index(column)
        return self.write(t.set_column(i, column, arr) if i >= 0 else t.append_column(column, arr), name)


DROP = object()


@pytest.fixture
def tree(tmp_path) -> Tree:
    jobs = _jobs()
    suite = tmp_path / "data" / "suite.parquet"
    write_suite(suite, jobs)
    rows = synthetic_rollout_rows(jobs, SEEDS)
    results = tmp_path / "results"
    make_run(results / "run-a", "run-a", suite, rows, SEEDS)
    make_run(results / "run-b", "run-b", suite, rows, SEEDS, suite_key="dataset")
    # goinav's runner also writes `blocks`: run-a carries it, so its consistency is checked.
    t = pq.read_table(results / "run-a" / "rollouts.parquet")
    blocks = pa.array([len(p) - 1 for p in t.column("positions").to_pylist()], type=pa.int64())
    pq.write_table(with_format(t.append_column("blocks", blocks)), results / "run-a" / "rollouts.parquet")
    (tmp_path / "outside").mkdir()
    return Tree(results, suite, tmp_path / "outside")


def invoke(*args):
    return CliRunner().invoke(app, ["score", *map(str, args)])


def leftovers(root: Path) -> list[str]:
    """Score files and temporaries anywhere below ``root``."""
    return sorted(
        str(p.relative_to(root))
        for p in root.rglob("*")
        if p.name.startswith(("scores", ".scores")) or ".tmp" in p.name or p.name == "plots"
    )


# --------------------------------------------------------------------------------- the faults


@dataclass(frozen=True)
class Fault:
    name: str
    inject: Callable[[Tree], object]
    """Breaks the tree; returns the text the one stderr line must contain (a str or a tuple of str)."""
    new: bool
    """Accepted before issue 17."""
    args: tuple = ()
    lines: int = 1
    """stderr lines: one per problem (one per run when a --suite fault hits every run)."""


FAULTS: list[Fault] = []


def fault(name: str, new: bool = False, args: tuple = (), lines: int = 1):
    def register(fn):
        FAULTS.append(Fault(name, fn, new, args, lines))
        return fn

    return register


def _positions(t: Tree, row: int, point: int, value) -> Path:
    pos = t.table().column("positions").to_pylist()
    pos[row][point] = value
    return t.set_column("positions", pos)


# Held: refused before issue 17 ------------------------------------------------------------------


@fault("missing column")
def _(t):
    p = t.write(t.table().drop_columns(["success"]))
    return f"{p}: missing column 'success'"


@fault("mistyped column")
def _(t):
    p = t.set_column("seed", [str(s) for s in t.table().column("seed").to_pylist()], pa.string())
    return f"{p}: column 'seed' has type string, expected int64"


@fault("null values")
def _(t):
    seeds = t.table().column("seed").to_pylist()
    return f"{t.set_column('seed', [None] + seeds[1:])}: column 'seed' has 1 null values"


@fault("NaN position")
def _(t):
    return f"{_positions(t, 4, 1, [float('nan'), 0.0])}: NaN or infinite positions in 1 rollouts"


@fault("infinite position")
def _(t):
    return f"{_positions(t, 4, 1, [0.0, float('inf')])}: NaN or infinite positions in 1 rollouts"


@fault("position outside the room")
def _(t):
    return f"{_positions(t, 0, 2, [4.2, 0.0])}: positions outside the room"


@fault("points that are not pairs")
def _(t):
    return f"{_positions(t, 0, 1, [0.0, 0.0, 1.0])}: positions must be [x, z] pairs"


@fault("a rollout with no positions")
def _(t):
    pos = t.table().column("positions").to_pylist()
    pos[3] = []
    return f"{t.set_column('positions', pos)}: rollouts with no positions"


@fault("duplicate (job, seed) rows")
def _(t):
    tab = t.table()
    return f"{t.write(pa.concat_tables([tab, tab.slice(0, 1)]))}: duplicate (job_id, seed) rows"


@fault("unknown job")
def _(t):
    rows = rollouts_table([("no-such-job", s, [[0.0, -1.0], [0.0, -0.8]], False) for s in SEEDS])
    p = t.write(pa.concat_tables([t.table("run-b"), rows]), "run-b")
    return (f"{p}: job_id not in the suite", "no-such-job")


@fault("different seed sets")
def _(t):
    tab = t.table()
    drop = (np.array(tab.column("seed").to_pylist()) == 44) & (
        np.array(tab.column("job_id").to_pylist()) == _jobs()[0]["job_id"]
    )
    return f"{t.write(tab.filter(pa.array(~drop)))}: jobs have different seed sets"


@fault("seeds other than run.json's")
def _(t):
    t.set_meta(seeds=[1, 2, 3])
    return "rollout seeds [42, 43, 44] differ from run.json seeds [1, 2, 3]"


@fault("missing suite jobs")
def _(t):
    tab = t.table()
    keep = pa.array([j != _jobs()[4]["job_id"] for j in tab.column("job_id").to_pylist()])
    return f"{t.write(tab.filter(keep))}: 1 of 5 suite jobs have no rollouts"


@fault("no rollouts")
def _(t):
    return f"{t.write(rollouts_table([]))}: no rollouts"


@fault("rollouts.parquet is not Parquet")
def _(t):
    p = t.run() / "rollouts.parquet"
    p.write_bytes(b"not parquet at all")
    return f"{p}: not a readable Parquet file"


@fault("rollouts.parquet truncated")
def _(t):
    p = t.run() / "rollouts.parquet"
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    return f"{p}: not a readable Parquet file"


@fault("rollouts.parquet missing")
def _(t):
    (t.run() / "rollouts.parquet").unlink()
    return f"{t.run() / 'rollouts.parquet'}: missing rollouts file"


@fault("run unfinished")
def _(t):
    (t.run() / "rollouts.parquet").unlink()
    (t.run() / "rollouts.partial.jsonl").write_text("")
    return (
        f"{t.run() / 'rollouts.parquet'}: missing rollouts file for run {t.run() / 'run.json'}; the run is "
        "unfinished (rollouts.partial.jsonl): finish it with goinav eval --resume"
    )


@fault("run.json missing")
def _(t):
    (t.run() / "run.json").unlink()
    return f"{t.run() / 'run.json'}: missing run.json"


@fault("run.json not JSON")
def _(t):
    (t.run() / "run.json").write_text("{not json")
    return f"{t.run() / 'run.json'}: not valid JSON"


@fault("run.json not an object")
def _(t):
    (t.run() / "run.json").write_text("[1, 2]")
    return f"{t.run() / 'run.json'}: expected a JSON object"


@fault("run.json without a name")
def _(t):
    return f"{t.set_meta(name=DROP)}: missing or empty string field 'name'"


@fault("malformed suite_sha256")
def _(t):
    return f"{t.set_meta(suite_sha256='abc')}: 'suite_sha256' must be the 64-hex-digit sha256"


@fault("suite hash mismatch")
def _(t):
    sha = hashlib.sha256(b"another suite").hexdigest()
    return f"{t.set_meta('run-b', suite_sha256=sha)}: suite_sha256 {sha} does not match"


@fault("non-integer seeds")
def _(t):
    return f"{t.set_meta(seeds=[42.0, 43, 44])}: 'seeds' must be a non-empty list of integers"


@fault("no seeds")
def _(t):
    return f"{t.set_meta(seeds=[])}: 'seeds' must be a non-empty list of integers"


@fault("non-finite costs")
def _(t):
    return (
        f"{t.set_meta(costs={'latency_ms_median': float('nan')})}: costs ['latency_ms_median'] must be finite"
    )


@fault("a path field that is not a string")
def _(t):
    return f"{t.set_meta(suite=5)}: 'suite' must be a path string"


@fault("two runs with one name")
def _(t):
    t.set_meta("run-b", name="run-a")
    return "run name 'run-a' is also used by"


@fault("suite not found")
def _(t):
    return (
        f"{t.set_meta(suite='/nonexistent/suite.parquet')}: no suite file at",
        "/nonexistent/suite.parquet",
    )


@fault("suite with a mistyped column", args=("--suite", "SUITE"))
def _(t):
    tab = pq.read_table(t.suite)
    i = tab.schema.get_field_index("map_boxes")
    pq.write_table(tab.set_column(i, "map_boxes", pa.array([["x"]] * tab.num_rows)), t.suite)
    return f"{t.suite}: column 'map_boxes' has type"


@fault("suite condition column disagrees", args=("--suite", "SUITE"))
def _(t):
    tab = pq.read_table(t.suite)
    pq.write_table(tab.append_column("condition", pa.array(["aligned-canonical"] * tab.num_rows)), t.suite)
    return f"{t.suite}: column 'condition' disagrees"


@fault("--suite with another hash", args=("--suite", "OUTSIDE/other.parquet"), lines=2)
def _(t):
    write_suite(t.outside / "other.parquet", _jobs()[:2])
    return f"suite_sha256 {t.meta()['suite_sha256']} does not match {t.outside / 'other.parquet'}"


@fault("--suite missing", args=("--suite", "OUTSIDE/none.parquet"))
def _(t):
    return f"{t.outside / 'none.parquet'}: suite file not found"


# New: accepted before issue 17 -------------------------------------------------------------------


@fault("run.json format of another major version", new=True)
def _(t):
    return f"{t.set_meta(format='goinav-rollouts/2')}: format 'goinav-rollouts/2' has major version 2"


@fault("run.json without a format tag", new=True)
def _(t):
    return f"{t.set_meta(format=DROP)}: missing format tag (expected goinav-rollouts/1)"


@fault("run.json with a foreign format tag", new=True)
def _(t):
    return f"{t.set_meta(format='rollouts-v1')}: format 'rollouts-v1' is not a goinav-rollouts/<version> tag"


@fault("rollouts.parquet without its format metadata", new=True)
def _(t):
    p = t.write(t.table(), tag=None)
    return f"{p}: missing format tag (expected goinav-rollouts/1) in the Parquet schema metadata"


@fault("rollouts.parquet format of another major version", new=True)
def _(t):
    return (
        f"{t.write(t.table(), tag='goinav-rollouts/2.0')}: format 'goinav-rollouts/2.0' has major version 2"
    )


@fault("negative seeds everywhere", new=True)
def _(t):
    t.set_column("seed", [-s for s in t.table().column("seed").to_pylist()])
    return f"{t.set_meta(seeds=[-42, -43, -44])}: 'seeds' must be non-negative integers"


@fault("negative seeds in the rollouts", new=True)
def _(t):
    p = t.set_column("seed", [-s if s == 42 else s for s in t.table().column("seed").to_pylist()])
    return f"{p}: negative seeds in 5 rollouts"


@fault("seed beyond int64", new=True)
def _(t):
    return f"{t.set_meta(seeds=[42, 43, 2**64])}: 'seeds' must be non-negative integers below 2**63"


@fault("repeated seeds", new=True)
def _(t):
    return f"{t.set_meta(seeds=[42, 43, 44, 44])}: 'seeds' must be distinct"


@fault("recorded start moved 3 m", new=True)
def _(t):
    x, z = t.table().column("positions").to_pylist()[0][0]
    p = _positions(t, 0, 0, [x + 3.0, z])
    return f"{p}: first position is not the job's start (off by more than 1 mm) in 1 rollouts"


@fault("recorded start moved 2 mm", new=True)
def _(t):
    x, z = t.table().column("positions").to_pylist()[7][0]
    p = _positions(t, 7, 0, [x, z + 0.002])
    return f"{p}: first position is not the job's start"


@fault("blocks disagree with the positions", new=True)
def _(t):
    p = t.set_column("blocks", [999] * t.table().num_rows)
    return f"{p}: column 'blocks' disagrees with positions (blocks != len(positions) - 1) in 15 rollouts"


@fault("blocks not integers", new=True)
def _(t):
    p = t.set_column("blocks", [1.0] * t.table().num_rows, pa.float64())
    return f"{p}: column 'blocks' has type double, expected an integer type"


@fault("rollouts.parquet symlinked outside DIR", new=True)
def _(t):
    p = t.run() / "rollouts.parquet"
    os.replace(p, t.outside / "rollouts.parquet")
    p.symlink_to(t.outside / "rollouts.parquet")
    return f"{p}: resolves to {t.outside / 'rollouts.parquet'}, outside {t.results}"


@fault("run.json symlinked outside DIR", new=True)
def _(t):
    p = t.run() / "run.json"
    os.replace(p, t.outside / "run.json")
    p.symlink_to(t.outside / "run.json")
    return f"{p}: resolves to {t.outside / 'run.json'}, outside {t.results}"


@fault("run folder symlinked outside DIR", new=True)
def _(t):
    os.replace(t.run("run-b"), t.outside / "run-b")
    t.run("run-b").symlink_to(t.outside / "run-b", target_is_directory=True)
    return f"{t.run('run-b')}: a symlinked run folder leading to {t.outside / 'run-b'}, outside {t.results}"


@fault("rollouts.parquet a broken symlink", new=True)
def _(t):
    p = t.run() / "rollouts.parquet"
    p.unlink()
    p.symlink_to(t.outside / "gone.parquet")
    return f"{p}: a broken symlink"


# Added with the crossing rate (issue 16): accepted before it -------------------------------------


@fault("suite deformable job without a curtain", new=True, args=("--suite", "SUITE"))
def _(t):
    tab = pq.read_table(t.suite)
    boxes = tab.column("physical_boxes").to_pylist()
    boxes[3] = [dict(b, kind="rigid") for b in boxes[3]]  # job 93 is deformable+gaussian
    i = tab.schema.get_field_index("physical_boxes")
    pq.write_table(tab.set_column(i, "physical_boxes", pa.array(boxes, tab.schema.field(i).type)), t.suite)
    return f"{t.suite}: 'deformable' disagrees with physical_boxes", _jobs()[3]["job_id"]


def _args(f: Fault, t: Tree) -> list[str]:
    return [a.replace("SUITE", str(t.suite)).replace("OUTSIDE", str(t.outside)) for a in f.args]


@pytest.mark.parametrize("f", FAULTS, ids=[f.name for f in FAULTS])
def test_fault_is_refused_in_one_line(tree, f):
    before = invoke(tree.results, "--json")  # the tree is sound before the fault
    assert before.exit_code == 0, before.output
    for p in tree.results.rglob("scores*"):
        p.unlink()
    needles = f.inject(tree)
    needles = (needles,) if isinstance(needles, str) else needles
    res = invoke(tree.results, *_args(f, tree))
    assert res.exit_code == 2, res.output
    lines = res.stderr.strip().splitlines()
    assert len(lines) == f.lines, lines
    assert all(n in lines[0] for n in needles), (needles, lines)
    assert res.stdout == ""
    assert leftovers(tree.results) == []


def test_the_fault_list():
    # The counts of the note: 30 faults were tried before it, 23 held; this module holds both.
    held = [f for f in FAULTS if not f.new]
    new = [f for f in FAULTS if f.new]
    assert len({f.name for f in FAULTS}) == len(FAULTS)
    assert len(held) >= 23 and len(new) >= 7


def test_no_runs_and_no_folder(tmp_path):
    (tmp_path / "empty").mkdir()
    res = invoke(tmp_path / "empty")
    assert res.exit_code == 2 and res.stderr.strip().endswith(
        "(expected " + f"{tmp_path / 'empty'}/<run>/run.json or {tmp_path / 'empty'}/run.json)"
    )
    res = invoke(tmp_path / "nowhere")
    assert res.exit_code == 2
    assert res.stderr.strip() == f"goinav score: {tmp_path / 'nowhere'}: no such file or directory"


def test_start_within_the_tolerance_is_accepted(tree):
    x, z = tree.table().column("positions").to_pylist()[0][0]
    _positions(tree, 0, 0, [x + 0.0005, z])
    assert invoke(tree.results).exit_code == 0


def test_a_symlinked_run_folder_inside_dir_is_noted_not_skipped_silently(tree):
    (tree.results / "latest").symlink_to(tree.run("run-a"), target_is_directory=True)
    res = invoke(tree.results, "--json")
    assert res.exit_code == 0, res.output
    assert set(json.loads(res.stdout)["runs"]) == {"run-a", "run-b"}  # run-a scored once, where it lies
    assert f"note: {tree.results / 'latest'}: a symlink to {tree.run('run-a')}, not followed" in res.stderr


def test_a_symlink_to_a_folder_without_runs_is_ignored(tree):
    (tree.results / "data").symlink_to(tree.suite.parent, target_is_directory=True)
    res = invoke(tree.results, "--json")
    assert res.exit_code == 0 and res.stderr == ""


def test_dir_itself_may_be_a_symlink(tree, tmp_path):
    (tmp_path / "link").symlink_to(tree.results, target_is_directory=True)
    assert invoke(tmp_path / "link").exit_code == 0


# ------------------------------------------------------------------------------- failed writes


class _FailingFile:
    """A file whose first write fails with ``code`` after the file was created (a full disk leaves a
    0-byte temporary behind unless the writer removes it)."""

    def __init__(self, f, code: int):
        self._f, self._code = f, code

    def write(self, data):
        raise OSError(self._code, os.strerror(self._code))

    def __getattr__(self, name):
        return getattr(self._f, name)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self._f.close()


def _failing_open(code: int, when: Callable[[str], bool]):
    import builtins

    def fake(file, mode="r", *args, **kw):
        f = builtins.open(file, mode, *args, **kw)
        return _FailingFile(f, code) if "w" in mode and when(os.fspath(file)) else f

    return fake


@pytest.mark.parametrize(
    "code, reason", [(errno.ENOSPC, "no space left on device"), (errno.EACCES, "permission denied")]
)
@pytest.mark.parametrize("which", ["scores.json", "scores.md"])
def test_score_write_failure_is_one_line_and_leaves_nothing(tree, monkeypatch, code, reason, which):
    from eval import report

    assert invoke(tree.results).exit_code == 0
    before = {p.name: p.read_bytes() for p in tree.results.glob("scores*")}
    # An earlier run's tables must survive whole: a fault on scores.md (the third) changes none.
    (tree.results / "scores.json").write_text("{}\n")
    before["scores.json"] = b"{}\n"
    monkeypatch.setattr(report, "open", _failing_open(code, lambda f: f".{which}." in f), raising=False)
    res = invoke(tree.results)
    assert res.exit_code == 1, res.output
    assert res.stderr.strip() == f"goinav score: {reason} writing {tree.results / which}"
    assert {p.name: p.read_bytes() for p in tree.results.glob("scores*")} == before
    assert [p for p in tree.results.rglob("*") if ".tmp" in p.name] == []


def test_plot_index_write_failure_is_one_line(tree, monkeypatch):
    from goinav_sim import files

    monkeypatch.setattr(
        files, "open", _failing_open(errno.ENOSPC, lambda f: "index.html" in f), raising=False
    )
    res = invoke(tree.results, "--plots")
    assert res.exit_code == 1, res.output
    # The target is named (the plots folder, or index.html itself when the writer names it).
    assert res.stderr.strip().startswith(
        f"goinav score: no space left on device writing {tree.results / 'plots'}"
    )
    assert len(res.stderr.strip().splitlines()) == 1
    assert [p for p in tree.results.rglob("*") if ".tmp" in p.name] == []


def test_eval_write_failure_leaves_no_temporary(tmp_path, monkeypatch):
    """The closed loop's writes (run.json, rollouts.parquet) on a full disk: the temporary is removed
    and the error names the target, not the temporary."""
    from test_closed_loop import JOBS, ToyEnv

    from eval.closed_loop import evaluate
    from eval.policies import ReferencePolicyFactory
    from eval.rollouts import write_failure
    from goinav_sim import files

    monkeypatch.setattr(
        files, "open", _failing_open(errno.ENOSPC, lambda f: "rollouts.parquet" in f), raising=False
    )
    with pytest.raises(OSError) as exc:
        evaluate(
            JOBS[:1],
            [42],
            ReferencePolicyFactory("oracle"),
            tmp_path / "r",
            env_factory=ToyEnv,
            progress=False,
        )
    assert (
        write_failure(exc.value) == f"no space left on device writing {tmp_path / 'r' / 'rollouts.parquet'}"
    )
    # run.json (written first) and the side-car stay: `--resume` finishes the run from them.
    assert sorted(p.name for p in (tmp_path / "r").iterdir()) == ["rollouts.partial.jsonl", "run.json"]


def test_eval_cli_write_failure_is_one_line(tmp_path, monkeypatch):
    import eval.closed_loop as cl

    (tmp_path / "ds").mkdir()
    (tmp_path / "ds" / "dataset.json").write_text("{}")
    (tmp_path / "ds" / "suite.parquet").write_bytes(b"")
    out = tmp_path / "r"

    def full_disk(*a, **kw):
        raise OSError(errno.ENOSPC, "No space left on device", str(out / f".run.json.{os.getpid()}.tmp"))

    monkeypatch.setattr(cl, "evaluate", full_disk)
    args = ["eval", "--policy", "oracle", "--dataset", tmp_path / "ds", "--out", out, "--no-progress"]
    res = CliRunner().invoke(app, [str(a) for a in args])
    assert res.exit_code == 1, res.output
    assert res.stderr.strip() == f"goinav eval: no space left on device writing {out / 'run.json'}"


def test_write_failure_names_the_target():
    from eval.rollouts import write_failure

    e = OSError(errno.ENOSPC, "No space left on device", f"/r/a/.scores.json.{os.getpid()}.tmp")
    assert write_failure(e) == "no space left on device writing /r/a/scores.json"
    e = OSError(errno.EACCES, "Permission denied", "/r/plots/.x.png.12.tmp.png")
    assert write_failure(e) == "permission denied writing /r/plots/x.png"
    assert write_failure(OSError(errno.ENOSPC, "x"), "/r/out") == "no space left on device writing /r/out"


def test_a_side_car_line_cut_by_a_full_disk_does_not_hide_later_rows(tmp_path):
    """A side-car whose last line a full disk cut short: the resume cuts it off, so the rows it
    appends stay readable by a further resume (before, they ran into the fragment and were redone)."""
    from test_closed_loop import JOBS, ToyEnv, zero_clock

    from eval.closed_loop import evaluate
    from eval.policies import ReferencePolicyFactory
    from eval.rollouts import SIDE_CAR

    def run(fail_on_reset=None, resume=False):
        return evaluate(JOBS, [42, 43], ReferencePolicyFactory("oracle"), tmp_path / "r", resume=resume,
                        env_factory=lambda: ToyEnv(fail_on_reset=fail_on_reset), progress=False, clock=zero_clock)  # fmt: skip

    with pytest.raises(KeyboardInterrupt):
        run(fail_on_reset=3)
    with open(tmp_path / "r" / SIDE_CAR, "a") as f:
        f.write('{"job_id": "L0001-aligned-can')  # the disk filled up mid-line
    with pytest.raises(KeyboardInterrupt):
        run(fail_on_reset=3, resume=True)  # two more rollouts, then cut again
    res = run(resume=True)
    assert (res.skipped, res.ran) == (4, 2)


def _split_run(t: Tree, parts: dict[str, list[str]], name: str = "model-x") -> None:
    """run-a's rollouts cut into folders by job, every part named ``name`` (goinav eval --name)."""
    table = t.table()
    jobs = table.column("job_id").to_pylist()
    for folder, keep in parts.items():
        rows = table.take([i for i, j in enumerate(jobs) if j in keep])
        make_run(t.results / "parts" / folder, name, t.suite, rows, SEEDS)


def test_parts_of_one_run_score_as_that_run(tree):
    """A run played in two folders (say the aligned group, then the inconsistent sample) under one
    --name scores as one row, with exactly the numbers of the same rollouts in one folder."""
    from eval.score import contract_json, score_directory

    ids = [j["job_id"] for j in _jobs()]
    _split_run(tree, {"aligned": ids[:2], "inconsistent": ids[2:]})
    make_run(tree.results / "parts" / "whole", "whole", tree.suite, tree.table(), SEEDS)
    doc = contract_json(score_directory(tree.results / "parts"))["runs"]
    assert sorted(doc) == ["model-x", "whole"]
    assert doc["model-x"] == doc["whole"]
    assert invoke(tree.results / "parts").exit_code == 0
    # the coverage rule applies to the union: two parts that leave a job out need --partial
    _split_run(tree, {"aligned": ids[:2], "inconsistent": ids[2:4]}, name="short")
    res = invoke(tree.results / "parts")
    assert (
        res.exit_code == 2
        and "run 'short'" in res.stderr
        and "1 of 5 suite jobs have no rollouts" in res.stderr
    )
    assert invoke(tree.results / "parts", "--partial").exit_code == 0


def _split_by_seed(t: Tree, parts: dict[str, tuple[list[str], list[int]]], name: str = "model-x") -> None:
    """run-a's rollouts cut into folders by (jobs, seeds), every part named ``name``."""
    table = t.table()
    jobs, seeds = table.column("job_id").to_pylist(), table.column("seed").to_pylist()
    for folder, (keep, keep_seeds) in parts.items():
        rows = table.take(
            [i for i, (j, s) in enumerate(zip(jobs, seeds, strict=True)) if j in keep and s in keep_seeds]
        )
        make_run(t.results / "seeds" / folder, name, t.suite, rows, keep_seeds)


def test_parts_that_play_other_seeds_score_as_one_run(tree):
    """Seed 42 of every job in one folder, seeds 43 and 44 of the aligned jobs and of the rest in two
    more (goinav eval --name, run later): one row, SR's mean and sd over the three seeds exactly as
    from one folder; a part that leaves a group's job without a seed the others have is refused."""
    from eval.score import contract_json, score_directory

    ids = [j["job_id"] for j in _jobs()]
    _split_by_seed(tree, {"s42": (ids, [42]), "s4344-a": (ids[:2], [43, 44]), "s4344-i": (ids[2:], [43, 44])})
    make_run(tree.results / "seeds" / "whole", "whole", tree.suite, tree.table(), SEEDS)
    doc = contract_json(score_directory(tree.results / "seeds"))["runs"]
    assert doc["model-x"] == doc["whole"]
    # seeds 43 and 44 of the aligned group only: the inconsistent group scores over seed 42 alone
    shutil.rmtree(tree.results / "seeds" / "s4344-i")
    shutil.rmtree(tree.results / "seeds" / "whole")
    groups = contract_json(score_directory(tree.results / "seeds"))["runs"]["model-x"]["groups"]
    assert groups["aligned"] == doc["whole"]["groups"]["aligned"]
    assert groups["inconsistent"]["sr_std"] == 0.0
    res = invoke(tree.results / "seeds")
    assert res.exit_code == 0
    assert (
        "model-x: the aligned group is over seeds 42 43 44, the inconsistent group is over seed 42"
        in res.stdout
    )
    # an uneven group (one inconsistent job with seed 43 too) is refused in one line
    _split_by_seed(tree, {"s43-one": (ids[2:3], [43])})
    res = invoke(tree.results / "seeds")
    assert res.exit_code == 2
    assert (
        "jobs of one suite group have different seeds across the parts: inconsistent: {42}, {42,43}"
        in res.stderr
    )
    # and two parts that play the same (job, seed) are refused
    shutil.rmtree(tree.results / "seeds" / "s43-one")
    _split_by_seed(tree, {"s42-again": (ids[:1], [42])})
    res = invoke(tree.results / "seeds")
    assert res.exit_code == 2 and f"play job {ids[0]} with seed 42" in res.stderr


def test_parts_that_differ_in_more_than_their_jobs_are_refused(tree):
    ids = [j["job_id"] for j in _jobs()]
    _split_run(tree, {"aligned": ids[:2], "inconsistent": ids[2:]})
    meta_path = tree.results / "parts" / "inconsistent" / "run.json"
    meta = json.loads(meta_path.read_text())
    meta_path.write_text(json.dumps({**meta, "model": "another", "suite_group": "inconsistent"}))
    res = invoke(tree.results / "parts")
    assert res.exit_code == 2
    assert res.stderr.strip().splitlines() == [
        f"goinav score: {meta_path}: run name 'model-x' is also used by "
        f"{tree.results / 'parts' / 'aligned' / 'run.json'}, and the two differ in model "
        "(parts of one run differ only in their jobs and seeds)"
    ]
    assert leftovers(tree.results) == []


def test_parts_recorded_before_a_config_field_existed_merge(tree):
    """A part whose model_config lacks a field (written by an older build: the field's default) is
    the same run as one that records the default; a real difference in the config still refuses."""
    from geomamba.config import preset

    ids = [j["job_id"] for j in _jobs()]
    _split_run(tree, {"aligned": ids[:2], "inconsistent": ids[2:]})
    config = preset("cpu").to_dict()
    older = {k: v for k, v in config.items() if k != "floor"}
    for part, model_config in (("aligned", config), ("inconsistent", older)):
        meta_path = tree.results / "parts" / part / "run.json"
        meta_path.write_text(json.dumps({**json.loads(meta_path.read_text()), "model_config": model_config}))
    res = invoke(tree.results / "parts")
    assert res.exit_code == 0, res.stderr
    changed = {**older, "ema": {**older["ema"], "fusion_rate": 0.99}}
    meta_path = tree.results / "parts" / "inconsistent" / "run.json"
    meta_path.write_text(json.dumps({**json.loads(meta_path.read_text()), "model_config": changed}))
    res = invoke(tree.results / "parts")
    assert res.exit_code == 2 and "differ in model_config" in res.stderr


def test_a_resume_with_other_seeds_says_how_to_add_them(tmp_path):
    """Seeds are part of a run's identity: a resume with others is refused, and the message names
    the way to add seeds (another --out under the same --name, merged by goinav score)."""
    from test_closed_loop import JOBS, ToyEnv, zero_clock

    from eval.closed_loop import evaluate
    from eval.policies import ReferencePolicyFactory

    def run(seeds, resume=False):
        return evaluate(JOBS[:1], seeds, ReferencePolicyFactory("oracle"), tmp_path / "r", resume=resume,
                        env_factory=ToyEnv, progress=False, clock=zero_clock)  # fmt: skip

    run([42])
    with pytest.raises(ValueError, match=r"seeds differs \(\[42\] vs \[42, 43\]\); to add seeds, play them into "
                       r"another --out under the same --name \(goinav score merges the parts\)"):  # fmt: skip
        run([42, 43], resume=True)


def test_parts_merge_when_only_one_records_its_checkpoint_file(tree):
    """checkpoint_file is newer than run.json's other fields: a part written before it existed merges
    with one that records it; two parts that record different files are two runs' and refused."""
    ids = [j["job_id"] for j in _jobs()]
    _split_run(tree, {"aligned": ids[:2], "inconsistent": ids[2:]})
    path = tree.results / "parts" / "aligned" / "run.json"
    ckpt = "runs/x/checkpoints/variational_last.safetensors"
    path.write_text(json.dumps({**json.loads(path.read_text()), "checkpoint_file": ckpt}))
    res = invoke(tree.results / "parts")
    assert res.exit_code == 0, res.stderr
    other = tree.results / "parts" / "inconsistent" / "run.json"
    other.write_text(
        json.dumps(
            {**json.loads(other.read_text()), "checkpoint_file": ckpt.replace("variational", "aligned")}
        )
    )
    res = invoke(tree.results / "parts")
    assert res.exit_code == 2 and "differ in checkpoint_file" in res.stderr

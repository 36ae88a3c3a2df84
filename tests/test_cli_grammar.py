"""One grammar for every `goinav` verb (issue 17, docs/architecture.md "The CLI grammar"), checked over
every registered command: its --help fits 80 columns uncut, a bad option value and an unknown option are
one line `goinav <verb>: ...` on stderr with exit 2, a failed check exits 1, the renamed spellings still
work for one release with a one-line notice. A new command fails `test_every_command_has_its_cases`
until it gets a row in BAD_VALUE."""

from __future__ import annotations

import errno
import json
import re
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest
import typer
import typer.rich_utils
from typer.testing import CliRunner

from goinav_cli import app

ROOT = Path(__file__).resolve().parent.parent
RECIPE = ROOT / "datasets" / "goinav-mini-v2.toml"


def _walk(cmd, path: tuple[str, ...] = ()):
    subs = getattr(cmd, "commands", None)
    if subs is None:
        yield path, cmd
        return
    yield path, cmd  # a group: its own help lists the commands
    for name, sub in sorted(subs.items()):
        yield from _walk(sub, (*path, name))


TREE = dict(_walk(typer.main.get_command(app)))
COMMANDS = sorted(p for p, c in TREE.items() if getattr(c, "commands", None) is None)
GROUPS = sorted(p for p, c in TREE.items() if getattr(c, "commands", None) is not None)


def invoke(*args, **kw):
    return CliRunner().invoke(app, [str(a) for a in args], **kw)


def one_error_line(res, command: tuple[str, ...], needle: str, code: int = 2) -> str:
    """The result is exit ``code`` with exactly one stderr line ``goinav <verb>: ...`` holding ``needle``."""
    assert res.exit_code == code, (res.exit_code, res.output)
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    assert lines[0].startswith(" ".join(("goinav", *command)) + ": "), lines[0]
    assert needle in lines[0], (needle, lines[0])
    assert "Traceback" not in res.output and "╭" not in res.stderr  # no traceback, no typer panel
    return lines[0]


# --- help at 80 columns -------------------------------------------------------------------------


@pytest.fixture
def columns80(monkeypatch):
    # typer reads TERMINAL_WIDTH once at import; rich reads COLUMNS whenever typer makes its console
    monkeypatch.setattr(typer.rich_utils, "MAX_WIDTH", 80)
    return {"COLUMNS": "80", "TERMINAL_WIDTH": "80"}


def _tokens(text: str) -> set[str]:
    return set(re.sub(r"[│╭╮╰╯─]", " ", text).split())


def _visible_params(cmd):
    return [p for p in cmd.params if not getattr(p, "hidden", False)]


@pytest.mark.parametrize("path", GROUPS + COMMANDS, ids=lambda p: " ".join(p) or "goinav")
def test_help_fits_80_columns(path, columns80):
    res = invoke(*path, "--help", env=columns80)
    assert res.exit_code == 0, res.output
    text = res.stdout
    lines = text.splitlines()
    assert len(lines) > 5
    assert "…" not in text and "..." not in text.replace("ARGS]...", ""), text  # rich's and click's cuts
    assert max(map(len, lines)) <= 80
    # every word of every help text and every option name arrives whole: a word wider than its column
    # would be cut with "…" or folded over two lines (then the pieces are not the word)
    tokens = _tokens(text)
    cmd = TREE[path]
    words = (cmd.help or "").split()
    for p in _visible_params(cmd):
        words += [*p.opts, *p.secondary_opts] if p.param_type_name == "option" else []
        words += (getattr(p, "help", None) or "").split()
    for name, sub in (getattr(cmd, "commands", None) or {}).items():
        words += [name, *(sub.help or "").split("\n\n")[0].split()]
    missing = sorted({w for w in words if w not in tokens})
    assert not missing, f"cut or folded at 80 columns: {missing}\n{text}"


# --- errors: one line, the verb, exit 2 ---------------------------------------------------------

# A bad option value per command: (args, a piece of the expected line). Checked before any real work.
BAD_VALUE = {
    ("diagnose",): (["--checkpoint", "{tmp}", "-d", "{tmp}", "--threads", "-1"], "'--threads'"),
    ("encode",): (["-d", "{tmp}", "--encoder", "pixelpool", "--batch-size", "many"], "'--batch-size'"),
    ("eval",): (["-d", "{tmp}", "-o", "{tmp}/o", "--policy", "oracle", "--group", "odd"], "unknown --group"),
    ("generate",): (["-r", "{tmp}/none.toml", "-o", "{tmp}/o", "--workers", "two"], "'--workers'"),
    ("info",): (["-d", "{tmp}/none"], "not a dataset root"),
    ("score",): (["{tmp}", "--by", "layout"], "unknown breakdown 'layout'"),
    ("sim", "identify"): (["--spacing", "0.1"], "--spacing must be at least 0.35"),
    ("sim", "show"): (["-o", "{tmp}/s.png", "--layout", "-3"], "--layout must be >= 0"),
    ("suite",): (["-r", "{tmp}/none.toml", "-o", "{tmp}/s.parquet"], "no such recipe file"),
    ("train",): (
        ["-d", "{tmp}", "-o", "{tmp}/o", "--set", "train.stage1_epochs=abc"],
        "--set train.stage1_epochs='abc': expected an integer",
    ),
    ("validate",): (["-d", "{tmp}/none"], "not a directory"),
}


def test_every_command_has_its_cases():
    assert len(COMMANDS) >= 10
    assert sorted(BAD_VALUE) == COMMANDS


@pytest.mark.parametrize("path", COMMANDS, ids=" ".join)
def test_bad_option_value_is_one_line_exit_2(path, tmp_path):
    args, needle = BAD_VALUE[path]
    res = invoke(*path, *(a.format(tmp=tmp_path) for a in args))
    one_error_line(res, path, needle)


# Every verb that reads a dataset root through --dataset, with what else it needs to get that far.
NOT_A_ROOT = {
    ("diagnose",): ["--checkpoint", "{tmp}/c.safetensors"],
    ("encode",): ["--encoder", "pixelpool"],
    ("eval",): ["-o", "{tmp}/o", "--policy", "oracle"],
    ("info",): [],
    ("train",): ["-o", "{tmp}/o"],
}


@pytest.mark.parametrize("path", sorted(NOT_A_ROOT), ids=" ".join)
def test_not_a_dataset_root_is_one_wording(path, tmp_path):
    """goinav_data.integrity.check_root is the one check: every verb words it the same and leaves
    nothing behind."""
    args = [a.format(tmp=tmp_path) for a in NOT_A_ROOT[path]]
    line = one_error_line(invoke(*path, "-d", tmp_path, *args), path, "not a dataset root")
    assert line.endswith(f"{tmp_path}: not a dataset root (no dataset.json)"), line
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("path", COMMANDS, ids=" ".join)
def test_unknown_option_is_one_line_exit_2(path):
    one_error_line(invoke(*path, "--no-such-option"), path, "no such option: --no-such-option")


def test_unknown_command_and_missing_option():
    one_error_line(invoke("nope"), (), "no such command 'nope'")
    one_error_line(invoke("sim", "nope"), ("sim",), "no such command 'nope'")
    one_error_line(invoke("sim", "show"), ("sim", "show"), "missing option '-o' / '--out'")
    for path in (("validate",), ("info",), ("train",), ("eval",)):
        one_error_line(invoke(*path), path, "missing option --dataset/-d DIR")
    one_error_line(invoke("suite", "-o", "x"), ("suite",), "missing option --recipe/-r FILE")


def test_the_real_entry_point_words_errors_the_same(tmp_path):
    """The console script's path (Typer.__call__, whatever the program is called): same single line."""
    cmd = [
        sys.executable,
        "-m",
        "goinav_cli",
        "train",
        "-d",
        str(tmp_path),
        "-o",
        str(tmp_path / "o"),
        "--set",
        "train.teacher=maybe",
    ]
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert res.returncode == 2 and res.stdout == ""
    assert res.stderr.splitlines() == [
        "goinav train: --set train.teacher='maybe': expected a boolean (true or false)"
    ]


@pytest.mark.parametrize(
    ("item", "expected"),
    [
        ("train.stage1_epochs=abc", "--set train.stage1_epochs='abc': expected an integer"),
        ("train.stage1_lr=fast", "--set train.stage1_lr='fast': expected a number"),
        ("train.teacher=2", "--set train.teacher='2': expected a boolean (true or false)"),
        ("train.ladder=5", "--set train.ladder='5': expected a tuple such as ((5, 0.0), (5, 0.1))"),
        ("train.nope=1", "--set train.nope: unknown config key"),
        ("stage1_epochs", "--set 'stage1_epochs': expected KEY=VALUE"),
        ("fusion.kind=mlp", "--set fusion.kind='mlp': expected one of"),
    ],
)
def test_set_errors_name_the_key_and_the_type(item, expected, tmp_path):
    res = invoke("train", "-d", tmp_path, "-o", tmp_path / "o", "--set", item)
    one_error_line(res, ("train",), expected)


def test_listings_need_nothing_else():
    res = invoke("encode", "--list")
    assert res.exit_code == 0 and {"pixelpool", "pixelpool-384"} <= set(res.stdout.split())
    keys = invoke("train", "--set", "help")
    assert keys.exit_code == 0 and "train.stage1_epochs:" in keys.stdout
    names = invoke("train", "--ablation", "help")
    assert names.exit_code == 0 and "no_ssm: corrector.enabled=false aux.enabled=false" in names.stdout
    planning = invoke("eval", "--set", "help")
    assert planning.exit_code == 0
    assert [line.split(":")[0] for line in planning.stdout.splitlines()] == [
        "odometry.infer_radius",
        "odometry.sigma",
        "corrector.reset_state",
        "planning.goal_fusion",
        "planning.precision",
        "planning.target",
    ]


def test_a_disk_error_is_one_line(monkeypatch, tmp_path):
    """An OSError escaping a command (here a full disk under `goinav suite`) is one line, exit 1; a path
    that does not exist is the user's mistake, exit 2."""
    import goinav_data.suite

    def full(*_a, **_k):
        raise OSError(errno.ENOSPC, "No space left on device", str(tmp_path / "s.parquet"))

    monkeypatch.setattr(goinav_data.suite, "write_suite", full)
    res = invoke("suite", "-r", RECIPE, "-o", tmp_path / "s.parquet")
    one_error_line(res, ("suite",), f"no space left on device: {tmp_path / 's.parquet'}", code=1)

    def gone(*_a, **_k):
        raise FileNotFoundError(errno.ENOENT, "No such file or directory", str(tmp_path / "x"))

    monkeypatch.setattr(goinav_data.suite, "write_suite", gone)
    res = invoke("suite", "-r", RECIPE, "-o", tmp_path / "s.parquet")
    one_error_line(res, ("suite",), "no such file or directory", code=2)


def test_user_errors_turns_only_its_types_into_one_line():
    """`with user_errors(T)`: a T raised inside is its message as one line `goinav <verb>: ...`, exit 2;
    another error passes through untouched (it is not the user's mistake)."""
    from goinav_sim.cli_grammar import make_app, user_errors

    demo = make_app()

    @demo.command("go")
    def go(kind: str) -> None:
        with user_errors(KeyError, ValueError):
            raise {"value": ValueError("bad input here"), "type": TypeError("a bug")}[kind]

    @demo.command("other")
    def other() -> None:  # a second command keeps typer from collapsing the group into `go`
        pass

    res = CliRunner().invoke(demo, ["go", "value"])
    assert res.exit_code == 2 and res.stderr.strip().splitlines() == ["goinav go: bad input here"]
    res = CliRunner().invoke(demo, ["go", "type"])
    assert res.exit_code == 1 and isinstance(res.exception, TypeError)


# --- failed checks exit 1 -----------------------------------------------------------------------


def test_validate_problems_exit_1(tmp_path):
    (tmp_path / "dataset.json").write_text("{}")
    res = invoke("validate", "-d", tmp_path)
    assert res.exit_code == 1 and res.stdout.strip()  # the problems, one per line, on stdout
    n = len(res.stdout.strip().splitlines())
    one_error_line(res, ("validate",), f"{tmp_path}: {n} problem", code=1)


def test_identify_failure_exits_1(monkeypatch):
    import goinav_sim.identifiability as ident

    row = {
        "scene": 2,
        "layout_id": 7,
        "views": "goal",
        "positions": 4,
        "far_pairs": 3,
        "near_median_mse": 10.0,
        "far_min_mse": 5.0,
        "violations": 1,
        "closest_pair": ((0.0, 0.0), (1.0, 1.0)),
        "ok": False,
    }
    monkeypatch.setattr(ident, "check", lambda *a, **k: ["result"])
    monkeypatch.setattr(ident, "as_rows", lambda results: [row])
    res = invoke("sim", "identify", "--layout", "7")
    assert "violations" in res.stdout
    one_error_line(res, ("sim", "identify"), "the check fails in scene 2", code=1)


# --- renamed spellings: kept one release, one notice line ----------------------------------------


def _dataset_root(tmp_path: Path) -> Path:
    (tmp_path / "dataset.json").write_text("{}")
    return tmp_path


def _fake_validate(monkeypatch, seen):
    import goinav_data.validate

    monkeypatch.setattr(goinav_data.validate, "validate", lambda root: seen.append(root) or [])


def _fake_info(monkeypatch, seen):
    import goinav_data.validate

    monkeypatch.setattr(goinav_data.validate, "info", lambda root: seen.append(root) or {"name": "x"})


def _fake_encode(monkeypatch, seen):
    import goinav_data.cache

    def build(dataset, encoder, **kw):
        seen.append(dataset)
        out = kw["cache_root"]
        out.mkdir(parents=True, exist_ok=True)
        (out / "cache.json").write_text(
            json.dumps(
                {
                    "created_with": {"frames": 1},
                    "streams": [],
                    "views": [],
                    "token_shape": [1, 1],
                    "dtype": "float16",
                    "content_sha256": "0" * 64,
                }
            )
        )
        return out

    monkeypatch.setattr(goinav_data.cache, "build_feature_cache", build)


def _fake_suite(monkeypatch, seen):
    import goinav_data.suite

    real = goinav_data.suite.write_suite
    monkeypatch.setattr(goinav_data.suite, "write_suite", lambda r, out: seen.append(r.name) or real(r, out))


def _fake_eval(monkeypatch, seen):
    import eval.closed_loop

    def evaluate(suite_file, seeds, factory, out, **kw):
        seen.append(kw["suite"])
        return SimpleNamespace(run={"name": "x", "summary": {"rollouts": 0}}, ran=0, skipped=0, sr=0.0)

    monkeypatch.setattr(eval.closed_loop, "evaluate", evaluate)


def _eval_root(tmp_path: Path) -> Path:
    (tmp_path / "suite.parquet").write_bytes(b"")
    return tmp_path


# command: (fake, old args, new args, what the library must receive, the notice's words)
ALIASES = {
    "validate": (_fake_validate, ["{d}"], ["-d", "{d}"], "{d}", "a positional DATASET", "--dataset/-d DIR"),
    "info": (
        _fake_info,
        ["{d}", "--json"],
        ["--dataset", "{d}", "--json"],
        "{d}",
        "a positional DATASET",
        "--dataset/-d DIR",
    ),
    "encode": (
        _fake_encode,
        ["{d}", "-e", "pixelpool", "--cache-root", "{d}/c"],
        ["-d", "{d}", "-e", "pixelpool", "--cache-root", "{d}/c"],
        "{d}",
        "a positional DATASET",
        "--dataset/-d DIR",
    ),
    "suite": (
        _fake_suite,
        [str(RECIPE), "-o", "{d}/s.parquet"],
        ["-r", str(RECIPE), "-o", "{d}/s.parquet"],
        "goinav-mini-v2",
        "a positional RECIPE",
        "--recipe/-r FILE",
    ),
    "eval": (
        _fake_eval,
        ["-d", "{d}", "-o", "{d}/o", "--policy", "random", "--suite", "aligned"],
        ["-d", "{d}", "-o", "{d}/o", "--policy", "random", "--group", "aligned"],
        "aligned",
        "--suite GROUP",
        "--group",
    ),
}


@pytest.mark.parametrize("command", sorted(ALIASES))
def test_old_spellings_work_with_one_notice(command, monkeypatch, tmp_path):
    fake, old, new, expected, old_words, new_words = ALIASES[command]
    root = _eval_root(_dataset_root(tmp_path))
    seen: list = []
    fake(monkeypatch, seen)
    fill = [a.format(d=root) for a in old]
    res = invoke(command, *fill)
    assert res.exit_code == 0, res.output
    notice = f"goinav {command}: {old_words} is deprecated and goes in the next release; use {new_words}"
    assert res.stderr.splitlines() == [notice]
    res_new = invoke(command, *(a.format(d=root) for a in new))
    assert res_new.exit_code == 0 and res_new.stderr == "", res_new.output
    want = expected.format(d=root)
    assert [str(s) for s in seen] == [want, want]  # both spellings reach the library as the same value
    assert res.stdout == res_new.stdout


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["validate", "{d}", "-d", "{d}/other"], "a positional DATASET and --dataset/-d DIR disagree"),
        (
            [
                "eval",
                "-d",
                "{d}",
                "-o",
                "{d}/o",
                "--policy",
                "random",
                "--suite",
                "aligned",
                "--group",
                "all",
            ],
            "--suite GROUP and --group disagree",
        ),
    ],
)
def test_old_and_new_spelling_together_must_agree(args, needle, monkeypatch, tmp_path):
    _fake_eval(monkeypatch, [])
    root = _eval_root(_dataset_root(tmp_path))
    filled = [a.format(d=root) for a in args]
    res = invoke(*filled)
    assert res.exit_code == 2 and needle in res.stderr and "Traceback" not in res.output
    assert res.stderr.splitlines()[-1].startswith(f"goinav {filled[0]}: ")

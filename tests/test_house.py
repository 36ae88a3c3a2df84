"""House rules that keep goinav easy to change (issue 13; docs/architecture.md): functions fit a screen."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("goinav_sim", "goinav_data", "geomamba", "eval")
MAX_BODY_LINES = 80


def long_functions(root: Path = ROOT, limit: int = MAX_BODY_LINES) -> list[str]:
    """Functions whose body (from its first statement, docstring included, to its last line) is longer
    than ``limit`` lines. The signature does not count, so a typer command's option list never does."""
    out = []
    for pkg in PACKAGES:
        for f in sorted((root / pkg).rglob("*.py")):
            for node in ast.walk(ast.parse(f.read_text(), str(f))):
                if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                    n = node.end_lineno - node.body[0].lineno + 1
                    if n > limit:
                        out.append(f"{f.relative_to(root)}:{node.lineno} {node.name} ({n} lines)")
    return out


def test_no_function_is_longer_than_a_screen():
    assert not long_functions(), "\n".join(long_functions())


def test_the_measure_sees_long_functions(tmp_path):
    pkg = tmp_path / "eval"
    pkg.mkdir()
    body = "\n".join(f"    x{i} = {i}" for i in range(MAX_BODY_LINES + 1))
    (pkg / "m.py").write_text(f"def short(a,\n    b):\n    return a\n\n\ndef long():\n{body}\n")
    assert long_functions(tmp_path) == [f"eval/m.py:6 long ({MAX_BODY_LINES + 1} lines)"]

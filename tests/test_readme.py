"""The README's Python examples run as written, and print the figures the README quotes.

A figure is a number in the comment of a ``print`` line (``print(...)  # 29.57 mm``); the block's
output must contain that number followed by the same unit, to the precision quoted (one unit in
the last quoted digit).
"""

from __future__ import annotations

import contextlib
import io
import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"
BLOCKS = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)

NUMBER = r"[-+]?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?"
#: a print line's trailing comment that starts with a number: "# 29.57 mm"
FIGURE = re.compile(rf"print\(.*#\s*(?P<num>{NUMBER})\s*(?P<unit>[^\s\d(,;]*)")


def figures(code: str) -> list[tuple[str, str]]:
    """(number as quoted, unit) of every figure quoted in a block's print comments."""
    return [(m["num"], m["unit"]) for m in map(FIGURE.search, code.splitlines()) if m]


def quoted_tolerance(num: str) -> float:
    """One unit in the last quoted digit: "29.57" → 0.01, "3e-5" → 1e-5."""
    mant, _, exp = num.lower().partition("e")
    decimals = len(mant.split(".")[1]) if "." in mant else 0
    return 10.0 ** (-decimals + (int(exp) if exp else 0))


def run_block(code: str) -> str:
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        exec(compile(code, str(README), "exec"), {})
    return out.getvalue()


@pytest.mark.parametrize("code", BLOCKS, ids=[f"block{i}" for i in range(len(BLOCKS))])
def test_readme_python_block_prints_the_figures_it_quotes(code, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    printed = run_block(code)
    for num, unit in figures(code):
        pattern = rf"({NUMBER})\s*{re.escape(unit)}" if unit else rf"({NUMBER})"
        values = [float(v) for v in re.findall(pattern, printed)]
        tol = quoted_tolerance(num)
        assert any(abs(v - float(num)) <= tol * (1 + 1e-9) for v in values), (
            f"the README quotes {num} {unit} (±{tol:g}) but the block printed:\n{printed}"
        )


def test_readme_quotes_figures_the_test_can_check():
    """The check above is not vacuous: the README's material example quotes its tip sag."""
    quoted = [f for code in BLOCKS for f in figures(code)]
    assert any(unit == "mm" for _, unit in quoted), quoted


def test_figure_parser():
    assert figures('print(f"sag {x:.2f} mm")  # 29.57 mm') == [("29.57", "mm")]
    assert figures("print(x)  # resting on the ground") == []
    assert figures("y = 2  # 3 mm") == []
    assert quoted_tolerance("29.57") == pytest.approx(0.01)
    assert quoted_tolerance("3e-5") == pytest.approx(1e-5)
    assert quoted_tolerance("1.4e-13") == pytest.approx(1e-14)


def test_readme_has_the_two_quick_start_commands():
    text = README.read_text()
    quick = text.split("## Quick start", 1)[1].split("##", 1)[0]
    assert "make demo" in quick and "make test" in quick


COMMANDS = [
    line.strip()
    for block in re.findall(r"```sh\n(.*?)```", README.read_text(), flags=re.S)
    for line in block.splitlines()
    if line.strip().startswith(".venv/bin/opsim ")
]


@pytest.mark.parametrize("command", COMMANDS)
def test_readme_opsim_commands_run(command, tmp_path):
    import shlex
    import subprocess
    import sys

    args = shlex.split(command.split("#")[0])[1:]
    (tmp_path / "out").mkdir()
    r = subprocess.run(
        [sys.executable, "-m", "opsim.cli", *args],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr[-2000:]

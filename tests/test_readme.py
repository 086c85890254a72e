"""The README's Python examples run as written."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"
BLOCKS = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)


@pytest.mark.parametrize("code", BLOCKS, ids=[f"block{i}" for i in range(len(BLOCKS))])
def test_readme_python_block_runs(code, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    exec(compile(code, str(README), "exec"), {})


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

"""Every script in examples/ runs, and what it prints is what physics (and the docs) expect.

``theory_proof.py``: every numbered check of the proof is an identity up to rounding, and the
lattice group moments are the hand-computed J = 2, 10, 18 m h² (6 face neighbours at h: Σ q_x²
= 2 h²; + 12 edge neighbours at √2 h: + 8 h²; + 8 corners: + 8 h²).

``sag_vs_iterations.py``: the physical solver's steady sag is the static equilibrium for every
iteration count, plain OP's sag falls as iterations are added, and the figures the README and
docs/theory.md quote from this script are what it prints.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"
TESTED = {"theory_proof.py", "sag_vs_iterations.py"}
NUM = r"[-+]?\d+(?:\.\d+)?(?:e[-+]?\d+)?"


def run(script: str, *args: str, cwd: Path) -> list[str]:
    r = subprocess.run(
        [sys.executable, str(EXAMPLES / script), *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, (
        f"{script} exited {r.returncode}:\n{r.stdout[-2000:]}{r.stderr[-2000:]}"
    )
    return r.stdout.splitlines()


def quoted(num: str) -> tuple[float, float]:
    """(value, one unit in its last quoted digit)."""
    decimals = len(num.split(".")[1]) if "." in num else 0
    return float(num), 10.0**-decimals


def test_every_example_has_a_test():
    assert {p.name for p in EXAMPLES.glob("*.py")} == TESTED


@pytest.mark.parametrize("seed", [0, 1, 7])
def test_theory_proof_checks_hold_to_rounding(seed, tmp_path):
    out = run("theory_proof.py", "--seed", str(seed), cwd=tmp_path)
    m = re.fullmatch(rf"max check residual: ({NUM})", out[-1])
    assert m, out[-1]
    # identities evaluated in float64 on O(1) data: rounding, far below the script's own 1e-9
    assert float(m[1]) < 1e-13, out[-1]
    J = {
        int(g): int(j)
        for g, j in (
            re.search(r"(\d+)-member group: .* J = (\d+) m h²", ln).groups()
            for ln in out
            if "-member group" in ln
        )
    }
    assert J == {7: 2, 19: 10, 27: 18}, J


@pytest.fixture(scope="module")
def sag_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("sag")
    out = run(
        "sag_vs_iterations.py", "--out", str(tmp / "sag.png"), "--json", str(tmp / "sag.json"),
        cwd=tmp,
    )  # fmt: skip
    assert (tmp / "sag.png").stat().st_size > 0
    return out, json.loads((tmp / "sag.json").read_text())


def test_sag_vs_iterations_physical_sag_is_the_static_one_for_every_iteration_count(sag_run):
    out, data = sag_run
    static = data["static_sag"]
    assert static > 0
    for r in data["rows"]:
        # settled to |Δsag| < 1e-7 relative per 10 steps: within 1e-5 of the static solve
        assert abs(r["physical_sag"] / static - 1) < 1e-5, r
    m = re.fullmatch(rf"physical sag spread: ({NUM})", out[-1])
    assert m, out[-1]
    phys = [r["physical_sag"] for r in data["rows"]]
    assert float(m[1]) == pytest.approx((max(phys) - min(phys)) / static, rel=0.06)
    assert float(m[1]) < 1e-5


def test_sag_vs_iterations_plain_op_sag_falls_with_iterations(sag_run):
    _, data = sag_run
    rows = sorted(data["rows"], key=lambda r: r["iterations"])
    op = [r["op_sag"] for r in rows]
    assert all(b < a for a, b in zip(op, op[1:])), op  # more iterations: stiffer
    assert op[-1] > data["static_sag"]  # and still softer than the physical model here


def _op_ratio_20_200(data) -> float:
    by_n = {r["iterations"]: r["op_sag"] for r in data["rows"]}
    return by_n[20] / by_n[200]


def test_readme_factor_between_20_and_200_iterations_is_what_the_script_prints(sag_run):
    _, data = sag_run
    text = " ".join((ROOT / "README.md").read_text().split())
    m = re.search(rf"plain OP's changes ({NUM})× between 20 and 200", text)
    assert m, "README: the plain-OP factor is gone or reworded"
    v, tol = quoted(m[1])
    assert abs(_op_ratio_20_200(data) - v) <= tol, (_op_ratio_20_200(data), m[1])


def test_theory_md_sag_figures_are_what_the_script_prints(sag_run):
    out, data = sag_run
    doc = " ".join((ROOT / "docs" / "theory.md").read_text().split())
    m = re.search(rf"changes by a factor ({NUM}) between 20 and 200 iterations", doc)
    assert m, "docs/theory.md: the plain-OP factor is gone or reworded"
    v, tol = quoted(m[1])
    assert abs(_op_ratio_20_200(data) - v) <= tol, (_op_ratio_20_200(data), m[1])
    m = re.search(rf"The static solve gives ({NUM}) mm \((\d+) iterations to 1e-9\)", doc)
    assert m, "docs/theory.md: the static-solve figure is gone or reworded"
    v, tol = quoted(m[1])
    assert abs(1e3 * data["static_sag"] - v) <= tol, (1e3 * data["static_sag"], m[1])
    assert int(m[2]) == data["static_iterations"], (
        f"docs/theory.md says {m[2]} iterations; the script took {data['static_iterations']}"
    )
    # the table: | n | plain OP sag, mm | physical sag, mm | physical / static − 1 |
    section = doc.split("**Sag against iterations**", 1)[1].split("![sag vs iterations]", 1)[0]
    rows = re.findall(rf"\| (\d+) \| ({NUM}) \| ({NUM}) \| [^|]+ \|", section)
    by_n = {r["iterations"]: r for r in data["rows"]}
    assert {int(n) for n, _, _ in rows} == set(by_n), rows
    for n, op, ph in rows:
        r = by_n[int(n)]
        for cell, got in ((op, r["op_sag"]), (ph, r["physical_sag"])):
            v, tol = quoted(cell)
            assert abs(1e3 * got - v) <= tol, f"docs/theory.md n = {n}: {cell} mm, ran {1e3 * got}"

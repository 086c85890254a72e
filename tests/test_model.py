"""opsim.model: the spring-frame model against OP, the ellipsoid quadrature, opsim verify."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

import opsim
from opsim import model as om


def _quats(rng, n):
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _group(seed=0, n=7, oriented=False, inverted=False):
    rng = np.random.default_rng(seed)
    rest = rng.uniform(-1, 1, size=(n, 3))
    F = np.eye(3) + rng.uniform(-0.3, 0.3, size=(3, 3))
    if inverted:
        F = np.diag([-1.0, 1, 1]) @ F
    cur = rest @ F.T + rng.normal(scale=0.05, size=(n, 3)) + 3.0
    m = rng.uniform(0.5, 2, size=n)
    kw = {}
    if oriented:
        kw = dict(
            rest_orientations=_quats(rng, n),
            orientations=_quats(rng, n),
            radii=rng.uniform(0.1, 0.5, size=(n, 3)),
        )
    return om.SpringFrame(rest, cur, m, k=50.0, **kw)


@pytest.mark.parametrize("oriented", [False, True])
@pytest.mark.parametrize("inverted", [False, True])
def test_equilibrium_is_ops_frame_and_ops_frame_has_no_net_force_or_torque(oriented, inverted):
    for seed in range(10):
        sf = _group(seed, oriented=oriented, inverted=inverted)
        c = sf.check()
        assert c["unique"]
        assert c["force"] < 1e-12 and c["torque"] < 1e-12, c
        assert c["translation"] < 1e-9 and c["rotation"] < 1e-9 and c["goals"] < 1e-9, c


def test_op_frame_matches_shape_match_kernel():
    sf = _group(3, oriented=True)
    op = sf.op_frame()
    sm = opsim.shape_match(
        sf.rest,
        sf.current,
        sf.masses,
        rest_orientations=sf.rest_orientations,
        orientations=sf.orientations,
        radii=sf.radii,
    )
    assert np.allclose(op.rotation, sm.rotation, atol=1e-12)
    assert np.allclose(op.goals, sm.goals, atol=1e-12)


def test_energy_is_minimal_at_equilibrium_and_force_is_minus_gradient():
    sf = _group(1, oriented=True)
    eq = sf.equilibrium()
    e0 = sf.energy(eq.rotation, eq.translation)
    rng = np.random.default_rng(2)
    for _ in range(5):
        d = rng.normal(scale=0.05, size=3)
        t = eq.translation + d
        assert sf.energy(eq.rotation, t) > e0
    # −∂E/∂t = F (finite differences, away from equilibrium)
    R, t = np.eye(3), eq.translation + 0.3
    f = sf.force(R, t)
    h = 1e-6
    for a in range(3):
        e = np.zeros(3)
        e[a] = h
        fd = (sf.energy(R, t + e) - sf.energy(R, t - e)) / (2 * h)
        assert abs(fd + f[a]) < 1e-6 * np.abs(f).max()


def test_rigid_motion_has_zero_energy():
    rng = np.random.default_rng(4)
    rest = rng.normal(size=(8, 3))
    q = _quats(rng, 1)[0]
    x, y, z, w = q
    R = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
    cur = rest @ R.T + [1.0, 2.0, 3.0]
    sf = om.SpringFrame(rest, cur, np.ones(8), k=10.0)
    eq = sf.equilibrium()
    assert eq.energy < 1e-25
    assert np.allclose(eq.rotation, R, atol=1e-12)


def test_collinear_group_rotation_is_not_unique_but_goals_are():
    rest = np.c_[np.linspace(-1, 1, 5), np.zeros(5), np.zeros(5)]
    cur = rest * 1.1 + np.array([0.0, 0.05, 0.0]) * np.arange(5)[:, None]
    sf = om.SpringFrame(rest, cur, np.ones(5), k=1.0)
    eq = sf.equilibrium()
    assert not eq.unique
    op = sf.op_frame()
    assert np.abs(eq.attachments - op.goals).max() < 1e-9


def test_quadrature_reproduces_derived_moment_not_printed_one():
    rng = np.random.default_rng(5)
    for _ in range(20):
        m = rng.uniform(0.1, 3)
        r = rng.uniform(0.1, 1.0, 3)
        q, qr = _quats(rng, 2)
        quad = om.ellipsoid_second_moment(m, r, q, qr)
        derived, printed = om.ellipsoid_closed_forms(m, r, q, qr)
        _, _, deg, bound = om.quadrature_rule()
        scale = m * (r**2).max() / 5
        assert deg == 3
        assert np.abs(quad - derived).max() / scale <= bound
        assert np.linalg.norm(quad - printed) / scale > 1e-3


ROOT = Path(__file__).resolve().parents[1]
NUM = r"\d+(?:\.\d+)?(?:e[-+]?\d+)?"


@pytest.fixture(scope="module")
def verify_seed0():
    """The README's run: ``opsim verify --groups 10000`` (seed 0), about 3 s."""
    return om.verify(groups=10_000, seed=0)


def _unique(res):
    return [r for r in res["categories"] if r["nonunique"] == 0]


def test_verify_errors_are_at_rounding_level(verify_seed0):
    """Thresholds near what the runs show (seeds 0–5, 10,000 groups: force ≤ 2.7e-14, torque
    ≤ 1.4e-13 and 5.3e-12 collinear, translation and goals ≤ 7.2e-13, rotation × curvature
    ≤ 3.3e-16, quadrature 1.7e-15) with a margin of 3–30×, instead of the module's pass
    thresholds 1e-9 / 1e-7, which a model wrong by a million ulps would pass."""
    for r in verify_seed0["categories"]:
        c = r["category"]
        assert r["max_force"] < 1e-13, (c, r["max_force"])
        assert r["max_torque"] < (1e-12 if r["nonunique"] == 0 else 2e-11), (c, r["max_torque"])
        if r["nonunique"]:
            continue
        assert r["max_translation"] < 2e-12, (c, r["max_translation"])
        assert r["max_goals"] < 2e-12, (c, r["max_goals"])
        # the rotation is as well determined as the energy's curvature allows: an error ε in
        # the torque turns it by ε / curvature (docs/theory.md §3)
        assert r["max_rotation"] * r["min_curvature"] < 1e-14, (c, r["max_rotation"])
        assert r["max_rotation"] < 1e-11 or c == "nearly-collinear", (c, r["max_rotation"])
    q = verify_seed0["quadrature"]
    assert q["max_error_derived"] < 1e-14 < q["bound"], q


def test_readme_verification_figures_are_what_the_run_gives(verify_seed0):
    """README: "net force and torque at OP's frame ≤ F relative, equilibrium within E of OP's
    (c, R)" for the README's command (10,000 groups, seed 0; collinear groups apart). Each
    figure must hold for every category with a unique rotation, and not overstate the run by
    more than 10×."""
    text = " ".join((ROOT / "README.md").read_text().split())
    assert "opsim verify --groups 10000" in text
    m = re.search(rf"net force and torque at OP's frame ≤ ({NUM}) relative", text)
    assert m, "README: the force/torque figure is gone or reworded"
    claimed_ft = float(m[1])
    m = re.search(rf"equilibrium within ({NUM}) of OP's", text)
    assert m, "README: the equilibrium figure is gone or reworded"
    claimed_eq = float(m[1])
    rows = _unique(verify_seed0)
    ft = max(max(r["max_force"], r["max_torque"]) for r in rows)
    eq = {r["category"]: max(r["max_translation"], r["max_rotation"], r["max_goals"]) for r in rows}
    worst = max(eq, key=eq.get)
    assert ft <= claimed_ft, f"README claims force, torque ≤ {claimed_ft:g}; the run gives {ft:.2g}"
    assert claimed_ft <= 10 * ft, f"README's {claimed_ft:g} overstates the run's {ft:.2g}"
    assert eq[worst] <= claimed_eq, (
        f"README claims equilibrium within {claimed_eq:g}; the run gives {eq[worst]:.2g} ({worst})"
    )
    assert claimed_eq <= 10 * eq[worst], f"README's {claimed_eq:g} overstates {eq[worst]:.2g}"


def test_theory_md_verification_table_is_the_runs_output(verify_seed0):
    """docs/theory.md §3 prints the table of ``opsim verify`` for seed 0: its rows must be what
    the run prints (counts exactly, rounding-level errors within 2×, curvatures within 10 %)."""
    doc = (ROOT / "docs" / "theory.md").read_text()
    block = doc.split("Result\nfor `--seed 0`", 1)[-1] if "Result\nfor" in doc else doc
    table = re.search(r"```\n(category .*?)```", block, flags=re.S)
    assert table, "docs/theory.md: the verify table is gone"
    doc_rows = {ln.split()[0]: ln.split() for ln in table[1].splitlines()[1:] if ln[:1].isalpha()}
    doc_rows = {k: v for k, v in doc_rows.items() if k in om.CATEGORIES}
    run = {r["category"]: r for r in verify_seed0["categories"]}
    assert set(doc_rows) == set(run), (set(doc_rows), set(run))
    cols = ["max_force", "max_torque", "max_translation", "max_rotation", "max_goals"]
    for c, cells in doc_rows.items():
        r = run[c]
        assert int(cells[1]) == r["groups"] and int(cells[2]) == r["nonunique"], (c, cells)
        for name, cell in zip(cols, cells[3:8]):
            doc_v, run_v = float(cell), r[name]
            ok = doc_v == run_v == 0 or (run_v > 0 and 0.5 <= doc_v / run_v <= 2)
            assert ok, f"docs/theory.md: {c} {name} {cell}, the run gives {run_v:.1e}"
        if r["min_curvature"] is not None:
            assert float(cells[8]) == pytest.approx(r["min_curvature"], rel=0.1), (c, cells[8])


def test_verify_passes_and_writes_json(tmp_path):
    res = om.verify(groups=2000, seed=1)
    assert res["passed"], om.format_table(res)
    by = {r["category"]: r for r in res["categories"]}
    assert set(by) == set(om.CATEGORIES)
    assert by["collinear"]["nonunique"] == 2000
    assert by["collinear-oriented"]["nonunique"] == 0
    assert "PASSED" in om.format_table(res)
    from opsim.cli import main

    out = tmp_path / "v.json"
    assert main(["verify", "--groups", "300", "--seed", "2", "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    assert data["passed"] and data["groups"] == 300


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(masses=np.zeros(3)),
        dict(k=0.0),
        dict(k=-1.0),
        dict(k=float("nan")),
        dict(current=np.full((3, 3), np.nan)),
        dict(rest=np.array([[0, 0, np.inf], [1, 0, 0], [0, 1, 0]])),
    ],
)
def test_bad_input_is_a_value_error(kwargs):
    args = dict(rest=np.eye(3), current=np.eye(3), masses=np.ones(3), k=1.0)
    args.update(kwargs)
    with pytest.raises(ValueError):
        om.SpringFrame(args["rest"], args["current"], args["masses"], k=args["k"])


def test_bad_ellipsoid_input_is_a_value_error():
    with pytest.raises(ValueError):
        om.SpringFrame(np.eye(3), np.eye(3), np.ones(3), radii=np.ones((3, 3)))
    with pytest.raises(ValueError):
        om.ellipsoid_second_moment(1.0, (1, 0, 1), (0, 0, 0, 1))
    with pytest.raises(ValueError):
        om.ellipsoid_second_moment(0.0, (1, 1, 1), (0, 0, 0, 1))
    with pytest.raises(ValueError):
        om.verify(groups=0)
    with pytest.raises(ValueError):
        om.verify(groups=10, categories=["nope"])

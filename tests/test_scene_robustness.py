"""Bad scene files give one line `opsim: error: <file>: <key>: ...` and exit status 2, never a
traceback, and nothing is written (issue 10)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from opsim import Scene
from opsim.cli import main as cli
from opsim.scene import SceneError

BALL = '[[bodies]]\nprimitive = "sphere"\n'


def run_cli(tmp_path, capsys, monkeypatch, text, *extra):
    """`opsim run scene.toml --out o -q` on ``text``: (exit status, stderr lines)."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "scene.toml").write_text(text)
    rc = cli(["run", "scene.toml", "--out", "o", "-q", "--no-preview", *extra])
    err = capsys.readouterr().err.strip().splitlines()
    return rc, err


@pytest.mark.parametrize(
    "text, extra, message",
    [
        ("[[planes]]\n", (), "scene.toml: bodies: the scene has no bodies"),
        ("name = 'empty'\n", (), "scene.toml: bodies: the scene has no bodies"),
        (
            "a = " + "[" * 50_000 + "]" * 50_000 + "\n",
            (),
            "scene.toml: invalid TOML (arrays or tables nested too deeply)",
        ),
        ("dt = 1e-300\n" + BALL, (), "scene.toml: dt: must lie in [1e-07, 1.0], got 1e-300"),
        (BALL + "spacing = 1e-300\n", (), "scene.toml: bodies[0].spacing: must lie in [1e-06"),
        (BALL + "spacing = 1e300\n", (), "scene.toml: bodies[0].spacing: must lie in [1e-06"),
        (
            BALL + "position = [1e300, 0, 0]\n",
            (),
            "scene.toml: bodies[0].position[0]: absurd value 1e+300",
        ),
        (BALL + "velocity = [0, 0, -1e12]\n", (), "scene.toml: bodies[0].velocity[2]: absurd"),
        ("gravity = [0, 0, -1e300]\n" + BALL, (), "scene.toml: gravity[2]: absurd value"),
        ("[[planes]]\noffset = 1e200\n" + BALL, (), "scene.toml: planes[0].offset: absurd"),
        (BALL + "density = 1e300\n", (), "scene.toml: bodies[0].density: absurd value"),
        (
            "duration = 1e12\n" + BALL,
            (),
            "scene.toml: duration: 1e+12 s at dt = 0.0166667 s is 6e+13 steps",
        ),
        (BALL + "seed = 18446744073709551616\n", (), "scene.toml: bodies[0].seed: must be in"),
        ("iterations = 18446744073709551616\n" + BALL, (), "scene.toml: iterations: must be in"),
        (BALL, ("--threads", "18446744073709551616"), "--threads: must be in 0..4096"),
        (BALL, ("--duration", "1e300"), "--duration: 1e+300 s at dt"),
        (BALL, ("--preview-frames", "0"), "--preview-frames: must be in 1..600"),
        (BALL + 'mesh = "x.obj"\n', (), "scene.toml: bodies[0]: give exactly one of mesh"),
        ('[[bodies]]\nmesh = "missing.stl"\n', (), "scene.toml: bodies[0].mesh: "),
        (BALL + 'up = "y"\n', (), "scene.toml: bodies[0].up: only for a mesh file"),
        ('units = "inch"\n' + BALL, (), "scene.toml: units: unknown value 'inch'"),
    ],
)
def test_bad_scenes_give_one_line_and_status_2(tmp_path, capsys, monkeypatch, text, extra, message):
    rc, err = run_cli(tmp_path, capsys, monkeypatch, text, *extra)
    assert rc == 2, err
    assert len(err) == 1, err
    assert err[0].startswith(f"opsim: error: {message}"), err[0]
    assert not (tmp_path / "o").exists()  # checked before anything is simulated or written
    assert not list(tmp_path.glob(".opsim-run-*"))


def test_scene_errors_are_value_errors_raised_before_building(tmp_path):
    (tmp_path / "s.toml").write_text("dt = 1e-300\n" + BALL)
    sc = Scene.load(tmp_path / "s.toml")  # parses: dt is a positive finite number
    with pytest.raises(SceneError, match=r"s.toml: dt: must lie in \[1e-07, 1.0\]") as e:
        sc.run(tmp_path / "out", progress=False)
    assert isinstance(e.value, ValueError)
    assert not (tmp_path / "out").exists()
    with pytest.raises(SceneError, match="bodies: the scene has no bodies"):
        Scene().build()
    with pytest.raises(SceneError, match="threads: must be an integer in 0..4096"):
        Scene.from_toml(BALL).build(threads=2**64)


def test_the_entry_point_prints_no_traceback(tmp_path):
    """The real `opsim` process: one line on stderr, exit status 2."""
    (tmp_path / "deep.toml").write_text("a = " + "[" * 50_000 + "]" * 50_000 + "\n")
    r = subprocess.run(
        [sys.executable, "-m", "opsim.cli", "run", "deep.toml", "--out", "o", "-q"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == [
        "opsim: error: deep.toml: invalid TOML (arrays or tables nested too deeply)"
    ]
    assert "Traceback" not in r.stderr and not (tmp_path / "o").exists()


def test_summary_json_is_strict_json_for_a_body_far_from_the_origin(tmp_path):
    """Large but accepted coordinates: summary.json holds finite numbers only (strict JSON)."""
    (tmp_path / "far.toml").write_text(
        "duration = 0.1\n[[bodies]]\nprimitive = { kind = 'sphere', radius = 0.2 }\n"
        "spacing = 0.1\nposition = [9e5, -9e5, 9e5]\n[output]\npreview = false\n"
    )
    s = Scene.load(tmp_path / "far.toml").run(tmp_path / "out", progress=False)
    text = (tmp_path / "out" / "summary.json").read_text()
    data = json.loads(text, parse_constant=lambda c: pytest.fail(f"non-finite {c} in JSON"))
    assert data["finite"] is True and s["bodies"][0]["center_of_mass_start_m"][0] > 8.9e5

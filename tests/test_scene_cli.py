"""Command-line outputs: every --json / --out creates its folder; `opsim fem` warns when a
linear (small-strain) solution moves more than 10 % of the body's size."""

from __future__ import annotations

import json

from opsim.cli import main as cli

BEAM = ["--length", "1", "--width", "0.1", "--height", "0.1", "--nu", "0.3", "--density", "1000"]


def test_fem_json_into_a_new_folder_and_the_small_strain_warning(tmp_path, capsys):
    out = tmp_path / "new" / "dir" / "sag.json"
    # E = 1 MPa: the README's example sags 1.47 m, 147 % of its length
    assert cli(["fem", "cantilever", *BEAM, "--E", "1e6", "--json", str(out)]) == 0
    cap = capsys.readouterr()
    data = json.loads(out.read_text())
    assert data["tip_deflection"] > 1.4
    (warning,) = data["warnings"]
    assert "is 147% of the body's size (1 m)" in warning and "--nonlinear" in warning
    assert warning in cap.err and "warning" not in cap.out
    # a stiff beam (E = 1 GPa, sag 1.5 mm) gets no warning; JSON on stdout is still pure JSON
    assert cli(["fem", "cantilever", *BEAM, "--E", "1e9", "--json"]) == 0
    cap = capsys.readouterr()
    assert "warnings" not in json.loads(cap.out) and cap.err == ""
    # a stretch of 30 % is no small strain either
    assert cli(["fem", "stretch", *BEAM, "--E", "1e6", "--strain", "0.3", "--json"]) == 0
    cap = capsys.readouterr()
    assert "30% of the body's size" in cap.err and json.loads(cap.out)["warnings"]


def test_verify_json_into_a_new_folder(tmp_path, capsys):
    out = tmp_path / "out" / "v.json"
    assert cli(["verify", "--groups", "50", "--category", "rigid", "--json", str(out)]) == 0
    assert json.loads(out.read_text())["passed"] is True
    assert f"wrote {out}" in capsys.readouterr().out


def test_run_out_into_a_new_nested_folder(tmp_path, capsys):
    out = tmp_path / "a" / "b" / "c"
    argv = ["run", "--out", str(out), "--duration", "0.1", "--no-preview", "-q"]
    assert cli([*argv, "--mesh-sequence", "obj", "--gltf-mode", "morph"]) == 0
    files = json.loads((out / "summary.json").read_text())["files"]
    assert "animation.glb" in files and "frames/frame_0003.obj" in files
    assert (out / "frames" / "frame_0003.obj").is_file()
    assert "frames/" in capsys.readouterr().out

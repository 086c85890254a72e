"""The core's modules and the package's subpackages depend one way (tools/layers.py)."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_rust_modules_and_python_packages_import_one_way():
    r = subprocess.run(
        [sys.executable, str(ROOT / "tools" / "layers.py")], capture_output=True, text=True
    )
    assert r.returncode == 0, r.stdout + r.stderr
    assert "one-way: ok" in r.stdout


def test_the_layer_check_fails_on_an_upward_use(tmp_path, monkeypatch):
    """The checker itself must catch a violation: a state module that uses the world."""
    sys.path.insert(0, str(ROOT / "tools"))
    try:
        import layers
    finally:
        sys.path.pop(0)
    src = tmp_path / "src"
    (src / "state").mkdir(parents=True)
    (src / "state" / "mod.rs").write_text("use crate::world::World;\n")
    (src / "world.rs").write_text("use crate::state::State;\n")
    monkeypatch.setattr(layers, "CORE", src)
    bad = layers.rust_violations()
    assert any("state (layer" in b and "uses world" in b for b in bad), bad

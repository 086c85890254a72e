"""Scene loading for the viewer: built-in names or TOML paths through :mod:`opsim.scene`."""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from pathlib import Path

from ..world import BodyHandle, World


@dataclass
class LoadedScene:
    """A built scene, as the viewer needs it."""

    name: str
    world: World
    handles: list[BodyHandle]
    skins: list = field(default_factory=list)  # one per body: a skin (.deform, .faces) or None


def _scene_module():
    try:
        return importlib.import_module("opsim.scene")
    except ModuleNotFoundError as exc:  # pragma: no cover - only while scene.py is missing
        if exc.name != "opsim.scene":
            raise
        return None


def builtin_names() -> list[str]:
    """Names of the built-in scenes (the scene picker's choices)."""
    mod = _scene_module()
    if mod is None:
        return sorted(_FALLBACK)
    return list(mod.builtin_names())


def load(name_or_path: str) -> LoadedScene:
    """Build a built-in scene by name, or a scene file by path.

    Raises ValueError naming the available scenes when ``name_or_path`` is neither.
    """
    names = builtin_names()
    path = Path(name_or_path)
    is_file = name_or_path not in names and (path.suffix == ".toml" or path.exists())
    if name_or_path not in names and not is_file:
        raise ValueError(
            f"unknown scene {name_or_path!r}; built-in scenes: {', '.join(names)} "
            "(or give the path of a .toml scene file)"
        )
    if is_file and not path.exists():
        raise FileNotFoundError(f"scene file not found: {name_or_path}")
    mod = _scene_module()
    if mod is None:
        return _FALLBACK[name_or_path]()
    built = mod.Scene.load(name_or_path).build()
    skins = list(getattr(built, "skins", None) or [None] * len(built.handles))
    label = path.stem if is_file else name_or_path
    return LoadedScene(label, built.world, list(built.handles), skins)


# --- temporary stand-ins until opsim.scene lands ----------------------------------------------
def _fallback_default() -> LoadedScene:
    from ..body import Body

    w = World(dt=1 / 60, iterations=10)
    h = w.add_body(Body.box((0.4, 0.4, 0.4), spacing=0.1, origin=(-0.2, -0.2, 0.4)))
    w.add_ground()
    return LoadedScene("default", w, [h], [None])


def _fallback_beam() -> LoadedScene:
    from ..body import Body

    w = World(dt=1 / 60, iterations=10)
    b = Body.box((1.0, 0.2, 0.2), spacing=0.05, origin=(-0.5, -0.1, 0.6), mode="linear", beta=0.3)
    b.pin(lambda p: p[:, 0] < -0.49)
    h = w.add_body(b)
    w.add_ground()
    return LoadedScene("beam", w, [h], [None])


_FALLBACK = {"default": _fallback_default, "beam": _fallback_beam}

"""Scene loading for the viewer: built-in names or TOML paths, through :mod:`opsim.scene`."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

from .. import scene as _scene
from ..world import BodyHandle, World

DEFAULT_COLOR = (214, 84, 28)


@dataclass
class LoadedScene:
    """A built scene, as the viewer needs it."""

    name: str
    world: World
    handles: list[BodyHandle]
    skins: list = field(default_factory=list)  # one per body: an opsim.skinning.Skin or None
    colors: list = field(default_factory=list)  # one per body: (r, g, b) in 0..255
    description: str = ""
    spec: object = None  # the opsim.scene.Scene it was built from (colliders, units)
    materials: list = field(default_factory=list)  # per body, what sets its stiffness


def builtin_names() -> list[str]:
    """Names of the built-in scenes (the scene picker's choices)."""
    return list(_scene.builtin_names())


def resolve(name_or_path: str) -> tuple[str, Path | None]:
    """Check a scene argument: ("builtin", None) or ("file", path).

    Raises ValueError naming the available scenes when it is neither a built-in scene nor a
    scene file, and FileNotFoundError for a missing ``.toml`` path.
    """
    names = builtin_names()
    path = Path(name_or_path)
    if path.is_file():
        return "file", path
    if name_or_path in names:
        return "builtin", None
    if path.suffix == ".toml" or os.sep in name_or_path:
        raise FileNotFoundError(f"scene file not found: {name_or_path}")
    raise ValueError(
        f"unknown scene {name_or_path!r}; built-in scenes: {', '.join(names) or '(none)'} "
        "(or give the path of a .toml scene file)"
    )


def load(name_or_path: str) -> LoadedScene:
    """Build a built-in scene by name, or a scene file by path (see :func:`resolve`)."""
    kind, path = resolve(name_or_path)
    sc = _scene.Scene.load(path if kind == "file" else name_or_path)
    built = sc.build()
    n = len(built.handles)
    colors = [_rgb255(c) for c in built.colors()] if hasattr(built, "colors") else []
    return LoadedScene(
        name=path.stem if kind == "file" else name_or_path,
        world=built.world,
        handles=list(built.handles),
        skins=list(built.skins) if built.skins else [None] * n,
        colors=colors if len(colors) == n else [DEFAULT_COLOR] * n,
        description=getattr(sc, "description", "") or "",
        spec=sc,
        materials=list(getattr(built, "materials", []) or []),
    )


def _rgb255(c) -> tuple[int, int, int]:
    v = [float(x) for x in c]
    if max(v) <= 1.0:
        v = [255.0 * x for x in v]
    return tuple(int(round(min(max(x, 0.0), 255.0))) for x in v[:3])

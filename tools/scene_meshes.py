"""Write the collider meshes of the built-in contact scenes into ``python/opsim/scenes/``.

* ``bowl.obj``: a thick-walled hemispherical bowl (inner radius 0.45 m, wall 0.04 m, rim at
  z = 0, opening up), a closed, outward-wound surface of revolution: a solid collider;
* ``open-box.obj``: an open box (0.7 × 0.7 × 0.3 m, no lid, floor at z = 0), five rectangles
  of zero thickness: a two-sided surface collider;
* ``ramp.obj``: a finite ramp, a 1.3 × 0.5 × 0.04 m slab (closed: solid), centred on the
  origin, to be tilted by the scene.

Run ``python tools/scene_meshes.py`` after changing a size here; the scenes refer to the files.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

OUT = Path(__file__).resolve().parents[1] / "python" / "opsim" / "scenes"


def bowl(inner: float = 0.45, wall: float = 0.04, arc: int = 24, sections: int = 64):
    """A closed bowl of revolution: outer arc from the bottom to the rim, the flat rim, the
    inner arc back down to the axis."""
    ro = inner + wall
    a = np.linspace(-0.5 * np.pi, 0.0, arc + 1)
    outer = np.c_[ro * np.cos(a), ro * np.sin(a)]
    inner_arc = np.c_[inner * np.cos(a), inner * np.sin(a)][::-1]
    prof = np.vstack([outer, inner_arc])
    prof[0, 0] = prof[-1, 0] = 0.0  # both ends on the axis: the surface closes
    m = trimesh.creation.revolve(prof, sections=sections)
    if m.volume < 0:
        m.invert()
    assert m.is_watertight and m.is_winding_consistent and m.volume > 0, "bowl not solid"
    return m


def open_box(size=(0.7, 0.7, 0.3)):
    """Floor and four walls, no lid: an open surface."""
    sx, sy, sz = (0.5 * size[0], 0.5 * size[1], size[2])
    v = np.array(
        [
            [-sx, -sy, 0],
            [sx, -sy, 0],
            [sx, sy, 0],
            [-sx, sy, 0],
            [-sx, -sy, sz],
            [sx, -sy, sz],
            [sx, sy, sz],
            [-sx, sy, sz],
        ],
        float,
    )
    quads = [(0, 3, 2, 1), (0, 1, 5, 4), (1, 2, 6, 5), (2, 3, 7, 6), (3, 0, 4, 7)]
    f = [t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))]
    return trimesh.Trimesh(v, f, process=False)


def main() -> None:
    for name, m in (
        ("bowl.obj", bowl()),
        ("open-box.obj", open_box()),
        ("ramp.obj", trimesh.creation.box((1.3, 0.5, 0.04))),
    ):
        m.export(OUT / name)
        print(f"{OUT / name}: {len(m.vertices)} vertices, {len(m.faces)} triangles")


if __name__ == "__main__":
    main()

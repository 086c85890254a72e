"""Golden determinism: a fixed scene's final state, hashed, against a recorded constant.

Comparing thread counts with each other (tests/test_engine.py) cannot see a change that every
thread count makes alike: a reordered sum, another rotation step, a changed default. This test
steps a fixed scene — an oriented 27-member lattice (the lattice box-sum path), a quadratic
body (the general path) and a ground plane with friction — 200 steps position-based and 50
steps with the physical integrator, with 1 and 2 threads, and compares the SHA-256 of the final
positions, orientations and velocities (little-endian float64 bytes) with
``tests/golden/determinism.json``.

A change of the floating-point results on purpose (a new algorithm, a reordered sum) re-records
the hashes:

    .venv/bin/python tests/test_determinism.py --update

and the commit says why the numbers changed. (The hash also depends on the platform's libm —
sin, cos, exp in the orientation updates — so a new platform may need a recording too.)
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

import numpy as np
import pytest

import opsim

GOLDEN = Path(__file__).resolve().parent / "golden" / "determinism.json"
UPDATE = ".venv/bin/python tests/test_determinism.py --update"

#: scene name → (integrator, steps)
SCENES = {"position-based": ("position-based", 200), "physical": ("physical", 50)}


def build(integrator: str, threads: int) -> opsim.World:
    """The fixed scene: nothing random, every parameter spelled out."""
    w = opsim.World(
        dt=1 / 60,
        iterations=10,
        gravity=(0.0, 0.0, -9.81),
        damping=0.5,
        solver="jacobi",
        threads=threads,
        integrator=integrator,
    )
    w.add_ground(height=0.0, friction=0.5)
    lattice = opsim.Body.box(
        spacing=0.05, counts=(5, 4, 3), density=1000.0, oriented=True, mode="rigid", alpha=1.0
    )
    w.add_body(lattice.translated((0.0, 0.0, 0.12)))
    quad = opsim.Body.box(
        spacing=0.05,
        counts=(3, 3, 4),
        density=500.0,
        oriented=True,
        mode="quadratic",
        beta=0.5,
        alpha=0.8,
        stiffness_k=2e4,
    )
    h = w.add_body(quad.translated((0.4, 0.0, 0.3)))
    # a tilted, spinning start so the rotations, contacts and friction all matter
    v = w.velocities
    v[h.slice] = [0.5, 0.2, 0.0]
    w.velocities = v
    av = w.angular_velocities
    av[h.slice] = [0.0, 3.0, 1.0]
    w.angular_velocities = av
    return w


def state_hash(w: opsim.World) -> str:
    h = hashlib.sha256()
    for a in (w.positions, w.orientations, w.velocities):
        h.update(np.ascontiguousarray(a, dtype="<f8").tobytes())
    return h.hexdigest()


def run(name: str, threads: int) -> str:
    integrator, steps = SCENES[name]
    w = build(integrator, threads)
    w.step(steps)
    assert np.all(np.isfinite(w.positions)), f"{name}: non-finite positions"
    return state_hash(w)


def record() -> dict:
    return {
        "_comment": (
            "SHA-256 of the final positions, orientations and velocities (little-endian "
            f"float64) of tests/test_determinism.py's scene. Re-record on purpose: {UPDATE}"
        ),
        **{
            name: {"integrator": SCENES[name][0], "steps": SCENES[name][1], "sha256": run(name, 1)}
            for name in SCENES
        },
    }


@pytest.mark.parametrize("threads", [1, 2])
@pytest.mark.parametrize("name", list(SCENES))
def test_fixed_scene_matches_the_recorded_hash(name, threads):
    golden = json.loads(GOLDEN.read_text())[name]
    assert golden["steps"] == SCENES[name][1] and golden["integrator"] == SCENES[name][0]
    got = run(name, threads)
    assert got == golden["sha256"], (
        f"{name} scene ({threads} thread(s)) hashes to {got}, recorded "
        f"{golden['sha256']}: the floating-point results changed. If that is intended, "
        f"re-record with `{UPDATE}` and say why in the commit."
    )


def test_the_scene_exercises_both_paths_and_the_ground():
    w = build("position-based", 1)
    assert w.num_lattice_bodies == 1  # the lattice body takes the box-sum path, not the quad one
    w.step(SCENES["position-based"][1])
    assert w.positions[:, 2].min() < 0.05  # it came down onto the ground
    assert w.positions[:, 2].min() > -1e-9


if __name__ == "__main__":
    if sys.argv[1:] != ["--update"]:
        sys.exit(f"usage: {UPDATE}")
    data = record()
    for threads in (2,):
        for name in SCENES:
            if run(name, threads) != data[name]["sha256"]:
                sys.exit(f"{name}: {threads} threads differ from 1 thread; not recorded")
    GOLDEN.parent.mkdir(exist_ok=True)
    GOLDEN.write_text(json.dumps(data, indent=2) + "\n")
    print(f"wrote {GOLDEN}")
    for name in SCENES:
        print(f"  {name}: {data[name]['sha256']}")

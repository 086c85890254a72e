"""The viewer's simulation: one thread owns the world; everyone else posts commands to it.

:class:`Simulation` wraps a built scene and exposes the viewer's actions (play, pause, step,
reset, load a scene, set a parameter, grab or hold a particle, pick one). Its methods act
directly and must be called from the thread that owns the world: either the simulation thread
started by :meth:`Simulation.start`, through :meth:`Simulation.post`, or any single thread when no
simulation thread runs (tests).

The simulation thread paces steps to real time (one step per ``dt`` of wall time, never catching
up by more than a quarter second), draws frames through a *renderer* at a bounded rate, and
rewrites the status file. GUI callbacks and browser clients never touch the world: they post
closures to a queue. A client that disconnects or misbehaves therefore cannot stop or corrupt the
simulation, and an exception in a command or a step is reported and survived.

Stiffness comes from α (plain OP, ``stiffness_from = "alpha"``: the position-based
integrator) or from a material (``stiffness_from = "material"``: Young's modulus ``E`` and
Poisson's ratio ``nu`` through :class:`opsim.Material`, on the physical integrator — implicit
Euler on the spring-frame energy, where ν acts through the volume term). A scene whose bodies
have materials (``material = {E, nu, density}``, :mod:`opsim.scene`) opens in material mode with
their own E and ν; moving the E or ν control sets it on every body that takes a material.
Switching mode rebuilds the world with the other integrator, keeping the state. A body takes a
material when :meth:`opsim.Material.terms` accepts it (a spacing, implicit groups, at least 3
particles across); oriented bodies keep their orientations, as the scene has them, and take the
material anyway (``note`` says the calibration is for point particles), unless
``point_particles`` is on: then they are rebuilt as point particles (the calibration is for
them). A body that cannot take one gets
the engine's default stiffness in material mode and says why.

A renderer is any object with the methods ``on_scene(sim)`` (a new world was built),
``on_frame(sim)`` (draw the current state), ``on_stats(sim, stats)`` (live readout) and
``on_error(sim, message)``; all are called on the simulation thread.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import queue
import sys
import threading
import time
import traceback
import warnings
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..material import MIN_ACROSS, ORIENTED_WARNING, Material, lattice_across
from ..world import World
from . import scenes
from .geometry import energies

MODES = ("rigid", "linear", "quadratic")
#: Where the bodies' stiffness comes from: plain OP's α, or a material (E, ν).
STIFFNESS_FROM = ("alpha", "material")
DEFAULT_E = 1e4  # Pa, for scenes without materials

# Parameter name -> (lowest, highest) accepted by set_param.
PARAM_RANGES: dict[str, tuple[float, float]] = {
    "alpha": (0.0, 1.0),
    "beta": (0.0, 1.0),
    "iterations": (1, 200),
    "dt": (1e-5, 0.1),
    "damping": (0.0, 100.0),
    "E": (1.0, 1e10),  # Pa
    "nu": (0.0, 0.49),
}
OTHER_PARAMS = ("mode", "stiffness_from", "point_particles")


class NullRenderer:
    """A renderer that draws nothing (headless runs and tests)."""

    def on_scene(self, sim: Simulation) -> None:
        pass

    def on_frame(self, sim: Simulation) -> None:
        pass

    def on_stats(self, sim: Simulation, stats: dict) -> None:
        pass

    def on_error(self, sim: Simulation, message: str) -> None:
        pass


@dataclass
class _Hold:
    index: int
    was_pinned: bool
    target: np.ndarray
    offset: np.ndarray


class Simulation:
    """A scene being simulated for the viewer.

    Parameters
    ----------
    scene : built-in scene name or scene file path.
    renderer : see the module docstring; :class:`NullRenderer` by default.
    status_file : path rewritten (atomically, about 5 times a second while the thread runs) with
        a JSON status: parameters, step count, time, timings, energy and a digest of the state.
    fps : highest frame rate sent to the renderer.
    """

    def __init__(
        self,
        scene: str = "default",
        *,
        renderer=None,
        status_file: str | os.PathLike | None = None,
        fps: float = 30.0,
    ):
        if not fps > 0:
            raise ValueError(f"fps: must be > 0, got {fps!r}")
        self.renderer = renderer or NullRenderer()
        self.status_file = Path(status_file) if status_file is not None else None
        self.fps = float(fps)
        self.playing = True
        self.steps = 0  # steps since the scene was (re)loaded
        self.time_offset = 0.0  # simulated time carried over world rebuilds
        self.picked: int | None = None
        self.error: str | None = None
        self.step_ms = 0.0
        self.frame_rate = 0.0
        self.realtime = 0.0
        self.extra_status: dict[str, Any] = {}
        self._holds: dict[str, _Hold] = {}
        self._commands: queue.Queue = queue.Queue()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._dirty = True
        self._frames: list[float] = []
        self._scene_arg = scene
        self._load(scene, keep_params=False)

    # --- scene ----------------------------------------------------------------------------
    @property
    def world(self) -> World:
        return self.scene.world

    def _load(self, name: str, keep_params: bool) -> None:
        loaded = scenes.load(name)
        old = getattr(self, "params", None)
        self.scene = loaded
        self._scene_arg = name
        self.steps = 0
        self.time_offset = 0.0
        self.picked = None
        self._holds.clear()
        self.error = None
        w = loaded.world
        bodies = [h.body for h in loaded.handles]
        # The scene's bodies, without their materials: rebuilds start from them, and
        # _apply_material sets the materials (the scene's or the controls').
        self._materials = [h.body.material for h in loaded.handles]
        self._originals = [replace(b, material=None) for b in bodies]
        self._support = [material_support(b) for b in bodies]
        self._alpha_saved = None
        first = next((m for m in self._materials if m is not None), None)
        physical = w.integrator == "physical"
        self.params = {
            "alpha": float(np.mean(w.alpha)),
            "beta": float(bodies[0].beta) if bodies else 0.0,
            "mode": bodies[0].mode if bodies else "rigid",
            "iterations": int(w.iterations),
            "dt": float(w.dt),
            "damping": float(w.damping),
            "stiffness_from": "material" if physical else "alpha",
            "E": first.E if first is not None else DEFAULT_E,
            "nu": min(first.nu, PARAM_RANGES["nu"][1]) if first is not None else 0.0,
            "point_particles": False,
        }
        if physical:  # the scene's own materials, set as material mode sets them
            reports = getattr(loaded, "materials", None) or [{}] * len(bodies)
            for s, m, rep in zip(self._support, self._materials, reports):
                s.update(error=None, E_set=None if m is None else m.E, info=rep.get("terms"))
        offsets, members = w.group_structure()
        self._offsets = np.asarray(offsets, np.int64)
        self._members = np.asarray(members, np.int64)
        self._group_of = np.repeat(np.arange(len(self._offsets) - 1), np.diff(self._offsets))
        overrides = self.overrides if keep_params else set()
        self.overrides: set[str] = set()  # parameters the user changed since the scene loaded
        if old is not None:
            for key in ("alpha", "iterations", "dt", "damping", "E", "nu", "point_particles"):
                if key in overrides:
                    self.set_param(key, old[key])
            beta = old["beta"] if "beta" in overrides else self.params["beta"]
            mode = old["mode"] if "mode" in overrides else self.params["mode"]
            if (beta, mode) != (self.params["beta"], self.params["mode"]):
                self._set_goal(beta, mode)
            if "stiffness_from" in overrides:
                self.set_param("stiffness_from", old["stiffness_from"])
            self.overrides = {k for k in overrides if k in self.params}
        self._dirty = True
        self.renderer.on_scene(self)

    def load(self, name: str) -> None:
        """Build scene ``name`` (its own parameters) and start it from its initial state."""
        self._load(name, keep_params=False)

    def reset(self) -> None:
        """Restart the current scene from its initial state, keeping the parameters set
        through :meth:`set_param` since it was loaded."""
        self._load(self._scene_arg, keep_params=True)

    @property
    def scene_name(self) -> str:
        return self.scene.name

    @property
    def scene_arg(self) -> str:
        """The built-in name or file path the current scene was loaded from."""
        return self._scene_arg

    # --- parameters -----------------------------------------------------------------------
    def set_param(self, name: str, value) -> None:
        """Set a parameter live: ``alpha`` (of every particle; in material mode of the bodies
        without a material), ``beta`` and ``mode`` (of every body), ``iterations``, ``dt``,
        ``damping``, ``stiffness_from`` ("alpha" or "material"), ``E`` (Pa), ``nu`` and
        ``point_particles`` (material mode rebuilds oriented lattice bodies as point
        particles). A value out of range raises ValueError and changes nothing; an E that plain
        OP cannot reach does not raise (see :meth:`material_status`)."""
        if name == "mode":
            if value not in MODES:
                raise ValueError(f"mode: unknown mode {value!r}; expected one of {MODES}")
            if value != self.params["mode"]:
                self._set_goal(self.params["beta"], value)
            self.overrides.add(name)
            return
        if name == "stiffness_from":
            if value not in STIFFNESS_FROM:
                raise ValueError(f"stiffness_from: expected one of {STIFFNESS_FROM}, got {value!r}")
            if value != self.params["stiffness_from"]:
                self._set_stiffness_from(value)
            self.overrides.add(name)
            return
        if name == "point_particles":
            value = bool(value)
            if value != self.params["point_particles"]:
                if self.material_mode:
                    # Through α mode and back: the saved α of every body is restored first.
                    self._set_stiffness_from("alpha")
                    self.params["point_particles"] = value
                    self._set_stiffness_from("material")
                else:
                    self.params["point_particles"] = value
            self.overrides.add(name)
            return
        if name not in PARAM_RANGES:
            names = list(PARAM_RANGES) + list(OTHER_PARAMS)
            raise ValueError(f"unknown parameter {name!r}; expected one of {names}")
        lo, hi = PARAM_RANGES[name]
        value = float(value)
        if not (lo <= value <= hi) or not math.isfinite(value):
            raise ValueError(f"{name}: must lie in [{lo}, {hi}], got {value!r}")
        w = self.world
        if name == "alpha":
            if self.material_mode:
                a = w.alpha
                a[self._alpha_mask()] = value
                w.alpha = a
            else:
                w.alpha = value
        elif name == "beta":
            if value != self.params["beta"]:
                self._set_goal(value, self.params["mode"])
            self.overrides.add(name)
            return
        elif name == "iterations":
            value = int(round(value))
            w.iterations = value
        elif name == "dt":
            w.dt = value
        elif name == "damping":
            w.damping = value
        self.params[name] = value
        self.overrides.add(name)
        if self.material_mode and name in ("E", "nu"):
            self._apply_material()

    @property
    def material_mode(self) -> bool:
        return self.params["stiffness_from"] == "material"

    def takes_material(self, b: int) -> bool:
        """Whether body ``b`` gets its stiffness from the material now."""
        return self.material_mode and self._support[b]["reason"] is None

    def material_of(self, b: int) -> Material:
        """The material body ``b`` takes in material mode: the scene's, with E and ν from the
        controls once they were moved (for a body without one: E, ν of the controls)."""
        s, m = self._support[b], self._materials[b]
        E = self.params["E"] if m is None or "E" in self.overrides else m.E
        nu = self.params["nu"] if m is None or "nu" in self.overrides else m.nu
        density = m.density if m is not None else s["density"]
        return Material(E=E, nu=min(nu, s["nu_max"]), density=density)

    def _alpha_mask(self) -> np.ndarray:
        """Particles whose α the α slider sets: all of them, in material mode those of the
        bodies without a material."""
        mask = np.ones(self.world.num_particles, bool)
        for b, h in enumerate(self.scene.handles):
            if self.takes_material(b):
                mask[h.slice] = False
        return mask

    def _bodies(self) -> list:
        """The scene's bodies with the current goal mode and β; in material mode the bodies
        that take a material stay rigid (β would take part of the calibrated stiffness away:
        the material sets it) and the oriented ones become point particles (unless
        ``point_particles`` is off), with their group radius for the material."""
        out = []
        for b, orig in enumerate(self._originals):
            body = replace(orig, beta=self.params["beta"], mode=self.params["mode"])
            if self.takes_material(b):
                oriented = body.oriented and not self.params["point_particles"]
                body = replace(
                    body,
                    oriented=oriented,
                    group_radius=self._support[b]["group_radius"],
                    mode="rigid",
                    beta=0.0,
                )
            out.append(body)
        return out

    def _set_stiffness_from(self, value: str) -> None:
        """Material mode: the world is rebuilt on the physical integrator and the materials
        set; α mode: rebuilt on the position-based one with the α it had before."""
        w = self.world
        if value == "material":
            if w.integrator != "physical":
                self._alpha_saved = w.alpha.copy()
            self.params["stiffness_from"] = "material"
            for s in self._support:
                s.update(error=None, E_set=None)
            self._rebuild(self._bodies(), integrator="physical")
            self._apply_material()
            return
        self.params["stiffness_from"] = "alpha"
        self._rebuild(self._bodies(), integrator="position-based")
        w = self.world
        if self._alpha_saved is not None and len(self._alpha_saved) == w.num_particles:
            w.alpha = self._alpha_saved
        for s in self._support:
            s.update(error=None, E_set=None)

    def _apply_material(self) -> None:
        """Set the material (:meth:`material_of`) of every body that takes one, on the world's
        integrator (physical in material mode). A body that refuses it (:meth:`Material.terms`)
        keeps its last parameters and records why."""
        w = self.world
        for b, h in enumerate(self.scene.handles):
            if not self.takes_material(b):
                continue
            s = self._support[b]
            mat = self.material_of(b)
            try:
                with warnings.catch_warnings():  # the panel shows it (info["oriented"])
                    warnings.filterwarnings("ignore", ORIENTED_WARNING, UserWarning)
                    s["info"] = mat.configure(w, h)  # on error the body keeps what it had
            except ValueError as exc:
                s["error"] = str(exc)
                continue
            s.update(error=None, E_set=mat.E, nu_set=mat.nu)
        self._dirty = True

    def material_status(self) -> dict:
        """Where the stiffness comes from, body by body: ``bodies`` lists each body's name,
        whether it takes the material (else ``reason``), its mean α, its mean k (1/s²) on the
        physical integrator, and in material mode the material it takes (``E``, ``nu``,
        ``density``), the last E applied (``E_set``), a ``note`` (oriented or blue-noise
        bodies: the calibration is for point particles on a cubic lattice) and an ``error``
        when the material was refused. ``error`` joins the bodies' errors."""
        w = self.world
        physical = w.integrator == "physical"
        alpha = w.alpha
        k = w.stiffness if physical else None
        rows = []
        for b, h in enumerate(self.scene.handles):
            s = self._support[b]
            takes = self.takes_material(b)
            row = {
                "name": getattr(self._originals[b], "name", f"body {b}"),
                "material": takes,
                "reason": s["reason"],
                "point_particles": not h.body.oriented,
                "alpha": float(np.mean(alpha[h.slice])),
            }
            if physical:
                gs = slice(h.group_start, h.group_start + h.group_count)
                row["k"] = float(np.mean(k[gs]))
            if takes:
                m = self.material_of(b)
                notes = [s["note"]] if s.get("note") else []
                if h.body.oriented:
                    notes.append("oriented particles: k from the point-particle calibration")
                row.update(
                    E=m.E,
                    nu=m.nu,
                    density=m.density,
                    E_set=s.get("E_set"),
                    error=s.get("error"),
                    note="; ".join(notes) or None,
                )
                info = s.get("info") or {}
                row["members"] = info.get("members")
            rows.append(row)
        errors = [f"{r['name']}: {r['error']}" for r in rows if r.get("error")]
        return {
            "stiffness_from": self.params["stiffness_from"],
            "integrator": w.integrator,
            "nu_applied": physical,
            "bodies": rows,
            "error": "; ".join(errors) or None,
        }

    def _set_goal(self, beta: float, mode: str) -> None:
        """Change β and the goal mode (the engine fixes them when a body is added: the world
        is rebuilt, see :meth:`_rebuild`)."""
        self.params["beta"] = float(beta)
        self.params["mode"] = mode
        self._rebuild(self._bodies())
        if self.material_mode:  # α is carried over; the physical solver's terms are not
            self._apply_material()

    def _rebuild(self, bodies: list, integrator: str | None = None) -> None:
        """Rebuild the world from ``bodies`` (the same particles and groups as now), on
        ``integrator`` (default: the world's), and copy the current state into it (plastic
        changes to the rest shape, if any, start over). Planes and the scene's colliders come
        along, scripted colliders where their motion has brought them."""
        old = self.world
        settings = old.settings()
        if integrator is not None:
            settings["integrator"] = integrator
        new = World(**settings)
        with warnings.catch_warnings():  # the material panel says it (terms["oriented"])
            warnings.filterwarnings("ignore", ORIENTED_WARNING, UserWarning)
            handles = [new.add_body(body) for body in bodies]
        for normal, offset, friction in old.planes:
            new.add_plane(normal, offset, friction)
        spec = self.scene.spec
        if spec is not None:
            from ..scene import _add_collider

            F = spec.length_factor()
            t0 = self.time_offset + old.time
            for i, c in enumerate(spec.colliders):
                _add_collider(new, c, F, f"colliders[{i}]", t0=t0)
        if new.num_groups == old.num_groups and new.integrator == old.integrator:
            new.stiffness = old.stiffness
        new.positions = old.positions
        new.velocities = old.velocities
        new.orientations = old.orientations
        new.angular_velocities = old.angular_velocities
        new.pinned = old.pinned
        new.alpha = old.alpha
        self.time_offset += old.time
        self.scene = replace(self.scene, world=new, handles=handles)
        self._dirty = True

    # --- running --------------------------------------------------------------------------
    def play(self) -> None:
        self.playing = True
        self._next_step = time.perf_counter()

    def pause(self) -> None:
        self.playing = False

    def toggle(self) -> None:
        self.pause() if self.playing else self.play()

    def step(self, n: int = 1) -> None:
        """Advance ``n`` steps now (also while paused); held particles stay on their targets."""
        for _ in range(int(n)):
            t0 = time.perf_counter()
            self.world.step(1)
            ms = 1e3 * (time.perf_counter() - t0)
            self.step_ms = ms if self.steps == 0 else 0.9 * self.step_ms + 0.1 * ms
            self.steps += 1
        self._dirty = True

    @property
    def time(self) -> float:
        """Simulated time since the scene was loaded, in s."""
        return self.time_offset + self.world.time

    # --- picking and grabbing -------------------------------------------------------------
    def pick(self, index: int | None) -> None:
        """Select a particle (its groups are shown) or clear the selection with None."""
        if index is not None and not 0 <= int(index) < self.world.num_particles:
            raise ValueError(f"pick: no particle {index}")
        self.picked = None if index is None else int(index)
        self._dirty = True

    def body_of(self, index: int) -> int | None:
        """Index of the body that particle ``index`` belongs to."""
        for b, h in enumerate(self.scene.handles):
            if h.start <= index < h.start + h.count:
                return b
        return None

    def groups_of(self, index: int) -> np.ndarray:
        """Indices of the groups that contain particle ``index``."""
        return np.unique(self._group_of[self._members == index])

    def own_group(self, index: int) -> int | None:
        """The group centred on ``index`` (implicit groups), else its first group, else None."""
        for h in self.scene.handles:
            if h.start <= index < h.start + h.count:
                if h.body.groups is None and h.group_count == h.count:
                    return h.group_start + index - h.start
                break
        ks = self.groups_of(index)
        return int(ks[0]) if len(ks) else None

    def group_members(self, k: int) -> np.ndarray:
        return self._members[self._offsets[k] : self._offsets[k + 1]]

    def group_slice(self, k: int) -> slice:
        return slice(int(self._offsets[k]), int(self._offsets[k + 1]))

    def hold(self, key: str, index: int, grab_point=None) -> None:
        """Pin particle ``index`` under a hold named ``key`` (a mouse drag, a gizmo). The
        particle then follows :meth:`move_hold` targets; ``grab_point`` is where it was grabbed
        (its offset from the particle is kept)."""
        self.release(key)
        n = self.world.num_particles
        if not 0 <= int(index) < n:
            raise ValueError(f"hold: no particle {index}")
        index = int(index)
        x = self.world.positions[index]
        offset = np.zeros(3) if grab_point is None else x - np.asarray(grab_point, float)
        was = any(h.index == index for h in self._holds.values())
        was_pinned = bool(self.world.pinned[index]) if not was else self._first_hold(index)
        self._holds[key] = _Hold(index, was_pinned, x.copy(), offset)
        pinned = self.world.pinned
        pinned[index] = True
        self.world.pinned = pinned
        self._dirty = True

    def _first_hold(self, index: int) -> bool:
        return next(h.was_pinned for h in self._holds.values() if h.index == index)

    def move_hold(self, key: str, point) -> None:
        """Move the particle held under ``key`` so that its grab point lies at ``point``."""
        h = self._holds.get(key)
        if h is None:
            return
        p = np.asarray(point, float).reshape(3)
        if not np.all(np.isfinite(p)):
            return
        h.target = p + h.offset
        pos = self.world.positions
        pos[h.index] = h.target
        self.world.positions = pos
        self._dirty = True

    def release(self, key: str) -> None:
        """Let go of the hold ``key``; the particle's own pin (if any) is restored."""
        h = self._holds.pop(key, None)
        if h is None:
            return
        if not any(o.index == h.index for o in self._holds.values()):
            pinned = self.world.pinned
            pinned[h.index] = h.was_pinned
            self.world.pinned = pinned
        self._dirty = True

    def held(self) -> dict[str, int]:
        return {k: h.index for k, h in self._holds.items()}

    # --- readout --------------------------------------------------------------------------
    def energy(self) -> tuple[float, float]:
        """(kinetic, gravitational potential) energy of the free particles in J."""
        w = self.world
        m = np.where(w.pinned, 0.0, w.masses)
        return energies(w.positions, w.velocities, m, w.gravity)

    def digest(self) -> str:
        """A short hash of positions and velocities: equal digests mean an unchanged state."""
        w = self.world
        h = hashlib.blake2b(digest_size=8)
        h.update(np.ascontiguousarray(w.positions, np.float64).tobytes())
        h.update(np.ascontiguousarray(w.velocities, np.float64).tobytes())
        return h.hexdigest()

    def stats(self) -> dict:
        kinetic, potential = self.energy()
        w = self.world
        return {
            "scene": self.scene_name,
            "playing": self.playing,
            "steps": self.steps,
            "time": self.time,
            "params": dict(self.params),
            "overrides": sorted(self.overrides),
            "fps": round(self.frame_rate, 2),
            "step_ms": round(self.step_ms, 4),
            "realtime": round(self.realtime, 3),
            "kinetic_energy": kinetic,
            "potential_energy": potential,
            "energy": kinetic + potential,
            "colors": [list(c) for c in self.scene.colors],
            "num_particles": w.num_particles,
            "num_groups": w.num_groups,
            "picked": self.picked,
            "held": self.held(),
            "error": self.error,
            "state_digest": self.digest(),
            "finite": bool(np.all(np.isfinite(w.positions))),
            "material": self.material_status(),
            "bodies": self.body_status(),
            "colliders": self.collider_status(),
            **self.extra_status,
        }

    def body_status(self) -> list:
        """Per body: name, centre of mass and lowest particle height (m) — the sag readout."""
        w = self.world
        x, m = w.positions, w.masses
        out = []
        for b, h in enumerate(self.scene.handles):
            xs, ms = x[h.slice], m[h.slice]
            com = (ms[:, None] * xs).sum(0) / max(ms.sum(), 1e-300)
            out.append(
                {
                    "name": getattr(self._originals[b], "name", f"body {b}"),
                    "com": [float(v) for v in com],
                    "lowest_z": float(xs[:, 2].min()),
                }
            )
        return out

    def collider_status(self) -> list:
        """Per collider: kind, motion and its pose now (position, quaternion x, y, z, w)."""
        w = self.world
        out = []
        for i, c in enumerate(w.colliders):
            p, q = w.collider_pose(i)
            out.append(
                {
                    "kind": c["kind"],
                    "motion": c["motion"],
                    "position": [float(v) for v in p],
                    "rotation": [float(v) for v in q],
                }
            )
        return out

    def write_status(self, stats: dict | None = None) -> None:
        if self.status_file is None:
            return
        stats = self.stats() if stats is None else stats
        tmp = self.status_file.with_name(self.status_file.name + ".tmp")
        tmp.write_text(json.dumps(stats, indent=1))
        os.replace(tmp, self.status_file)

    # --- thread ---------------------------------------------------------------------------
    def post(self, fn: Callable, *args, **kwargs) -> None:
        """Run ``fn(*args, **kwargs)`` on the simulation thread (or now, if none runs)."""
        if self._thread is None:
            self._run_command((fn, args, kwargs))
        else:
            self._commands.put((fn, args, kwargs))

    def call(self, fn: Callable, *args, timeout: float = 10.0, **kwargs):
        """Run ``fn`` on the simulation thread and return its result (waits up to timeout)."""
        if self._thread is None or threading.current_thread() is self._thread:
            return fn(*args, **kwargs)
        done = threading.Event()
        box: dict[str, Any] = {}

        def run():
            try:
                box["value"] = fn(*args, **kwargs)
            except BaseException as exc:  # handed back to the caller
                box["error"] = exc
            finally:
                done.set()

        self._commands.put((run, (), {}))
        if not done.wait(timeout):
            raise TimeoutError("the simulation thread did not answer")
        if "error" in box:
            raise box["error"]
        return box.get("value")

    def start(self) -> None:
        """Start the simulation thread (a daemon)."""
        if self._thread is not None:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._loop, name="opsim-sim", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 5.0) -> None:
        """Stop the simulation thread and wait for it."""
        t = self._thread
        if t is None:
            return
        self._stop.set()
        self._commands.put(None)
        t.join(timeout)
        self._thread = None

    def _report(self, message: str) -> None:
        self.error = message
        print(f"opsim view: {message}", file=sys.stderr, flush=True)
        try:
            self.renderer.on_error(self, message)
        except Exception:  # a broken renderer must not take the simulation down
            traceback.print_exc()

    def _run_command(self, cmd) -> None:
        fn, args, kwargs = cmd
        try:
            fn(*args, **kwargs)
        except Exception as exc:
            self._report(f"{getattr(fn, '__name__', 'command')} failed: {exc}")

    def _loop(self) -> None:
        now = time.perf_counter()
        self._next_step = now
        next_frame = now
        next_stats = now
        started = now
        window_start, window_steps, window_time = now, self.steps, self.time
        while not self._stop.is_set():
            now = time.perf_counter()
            if self.playing and now >= self._next_step:
                try:
                    self.step()
                except Exception as exc:
                    self.playing = False
                    self._report(f"the step failed and the simulation was paused: {exc}")
                self._next_step += self.world.dt
                if self._next_step < now - 0.25:  # too slow for real time: do not catch up
                    self._next_step = now
            now = time.perf_counter()
            if self._dirty and now >= next_frame:
                self._dirty = False
                try:
                    self.renderer.on_frame(self)
                except Exception:
                    traceback.print_exc()
                self._frames.append(now)
                next_frame = now + 1.0 / self.fps
            if now >= next_stats:
                self._frames = [t for t in self._frames if t > now - 1.0]
                self.frame_rate = len(self._frames) / min(1.0, max(now - started, 1e-3))
                if now - window_start >= 1.0 or self.steps < window_steps:
                    span = now - window_start
                    sim_span = self.time - window_time if self.steps >= window_steps else 0.0
                    self.realtime = sim_span / span if span > 0 else 0.0
                    window_start, window_steps, window_time = now, self.steps, self.time
                try:
                    stats = self.stats()
                    self.renderer.on_stats(self, stats)
                    self.write_status(stats)
                except Exception:
                    traceback.print_exc()
                next_stats = now + 0.2
            deadline = next_stats
            if self.playing:
                deadline = min(deadline, self._next_step)
            if self._dirty:
                deadline = min(deadline, next_frame)
            try:
                cmd = self._commands.get(timeout=max(0.0, deadline - time.perf_counter()))
            except queue.Empty:
                continue
            while cmd is not None:
                self._run_command(cmd)
                try:
                    cmd = self._commands.get_nowait()
                except queue.Empty:
                    break


def material_support(body) -> dict:
    """Whether ``body`` can take an :class:`opsim.Material` and the numbers the material needs.

    ``reason`` is None for a body :meth:`opsim.Material.terms` accepts: a ``spacing``, implicit
    groups and at least 3 particles through its thinnest side; otherwise it says why not.
    Blue-noise bodies take the cubic-lattice formula (``note`` says so). Oriented particles are
    allowed (``oriented`` is set): the viewer rebuilds them as point particles, which the
    calibration assumes, unless ``point_particles`` is off. ``group_radius`` is the longest
    link of the body's groups (the stencil the material is computed for), ``density`` that of
    its masses, ``across`` the particles through its thinnest side.
    """
    out = {"reason": None, "oriented": bool(body.oriented), "spacing": body.spacing}
    out.update(group_radius=None, across=None, density=None, error=None, E_set=None, note=None)
    out["nu_max"] = PARAM_RANGES["nu"][1]
    h = body.spacing
    method = getattr(body.sampling, "method", None)
    if body.groups is not None:
        out["reason"] = "explicit groups (the calibration needs implicit ones)"
    elif h is None or not h > 0:
        out["reason"] = "no lattice spacing"
    elif body.edges is None or len(body.edges) == 0:
        out["reason"] = "no groups"
    if out["reason"] is not None:
        return out
    x = np.asarray(body.positions, float)
    across = lattice_across(x, h)  # as opsim.Material counts
    if across < MIN_ACROSS:
        out["reason"] = (
            f"{across:.0f} particle(s) through its thinnest side (the calibration needs "
            f">= {MIN_ACROSS})"
        )
        return out
    e = np.asarray(body.edges, np.int64)
    r = float(np.max(np.linalg.norm(x[e[:, 0]] - x[e[:, 1]], axis=1)))
    m = np.asarray(body.masses, float)
    out.update(
        group_radius=max(r, h) * (1 + 1e-6),
        across=across,
        density=float(np.median(m[m > 0])) / h**3,
    )
    if method not in (None, "lattice"):
        # per-group k from each group's own volume and moment; no identified factors (c = 1)
        out["note"] = f"{method} sampling: k from each group's volume, no correction factors"
    return out

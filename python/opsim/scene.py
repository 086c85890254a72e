"""Scenes: a TOML description of bodies, planes and settings, built into a world and run.

A scene file (``docs/scenes.md`` documents every key) has top-level settings, a list of
``[[planes]]``, a list of ``[[bodies]]`` (each from a ``mesh`` file or a ``primitive``, with
its sampling, solver settings, pins and initial motion) and an ``[output]`` table::

    name = "drop"
    dt = 0.016666666666666666
    duration = 2.0

    [[planes]]              # the ground z = 0

    [[bodies]]
    name = "bear"
    primitive = { kind = "bear", height = 0.5 }
    position = [0.0, 0.0, 0.6]
    spacing = 0.04
    material = { E = 1e4, nu = 0.45, density = 1100 }   # Pa, -, kg/m³: a gelatin gel

A body's stiffness comes from a ``material`` (Young's modulus E, Poisson's ratio ν, density;
:class:`opsim.Material` maps them to the solver's parameters by homogenising the spring-frame
energy with corrections identified against FEM, ``docs/calibration.md``) or from plain OP's
``alpha`` ([OP11]); the scene's ``integrator`` is "physical" (implicit Euler on
the spring-frame energy, the default when any body has a material) or "position-based" (plain
OP, the default otherwise, where a material sets α through plain OP's map and a stiff material
is refused).

:meth:`Scene.load` reads a path or a built-in name (:func:`builtin_names`); a wrong key or
value is a :class:`SceneError` (a ValueError) naming the file and the key's path, e.g.
``scene.toml: bodies[0].spacing: expected a number, got 'abc'``; absurd values (a spacing of
1e-300, a position of 1e300, no bodies at all) are refused the same way by
:meth:`Scene.validate` before anything is built. Lengths are in the scene's ``units`` ("m",
"cm" or "mm"; a body may set its own) and converted to metres when the scene is built. :meth:`Scene.save` writes a
file that loads back to an equal scene. :meth:`Scene.build` makes the
:class:`opsim.World` (with body handles and skins); :meth:`Scene.run` simulates and writes the
outputs (:mod:`opsim.export`, :mod:`opsim.preview`).
"""

from __future__ import annotations

import copy
import math
import os
import shutil
import sys
import tempfile
import time
import warnings
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np

from .material import ORIENTED_WARNING

__all__ = [
    "UNITS",
    "BodySpec",
    "AttachmentSpec",
    "BuiltScene",
    "ColliderSpec",
    "OutputSpec",
    "PinSpec",
    "PlaneSpec",
    "Scene",
    "SceneError",
    "builtin_names",
    "load_builtin",
]

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

_BUILTIN_DIR = Path(__file__).with_name("scenes")

_SOLVERS = ("jacobi", "gauss-seidel")
_MODES = ("rigid", "linear", "quadratic")
_SAMPLINGS = ("lattice", "blue-noise")
_NEIGHBORS = ("radius", "knn")
_REGIONS = {"box": ("min", "max"), "plane": ("point", "normal"), "sphere": ("center", "radius")}
_PIN_MOTION = ("velocity", "angular_velocity", "keyframes", "pivot")

#: Length units a scene (or one body) may be written in, as metres per unit.
UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}
_UNIT_NAMES = {"m": "metres", "cm": "centimetres", "mm": "millimetres"}
_GLTF_MODES = ("skin", "morph")
_SEQUENCES = ("obj", "ply")
_UP = ("z", "y")
_INTEGRATORS = ("physical", "position-based")
#: Scene ``scheme`` -> the World's name for it (the physical integrator's time scheme).
_SCHEMES = {"euler": "implicit-euler", "midpoint": "midpoint"}
_MATERIAL_KEYS = ("E", "nu", "density", "damping_ratio")
_MAX_E = 1e12  # Pa: above diamond's 1.2e12

# What an input may be before it is called absurd (SI units, after the unit conversion).
_MAX_COORD = 1e6  # m: positions, pin regions, plane offsets
_MAX_SPEED = 1e6  # m/s, rad/s
_MAX_ACCEL = 1e6  # m/s²
_SPACING = (1e-6, 1e4)  # m
_DT = (1e-7, 1.0)  # s
_MAX_STEPS = 100_000_000
_MAX_FRAMES = 100_000
_MAX_THREADS = 4096


class SceneError(ValueError):
    """A scene (file, dict or command-line override) that cannot be run; the message names the
    file and the key. ``opsim`` prints it as one line and exits with status 2."""


# --- value checks -------------------------------------------------------------------------
class _Reader:
    """Type checks that raise ValueError("<file>: <key path>: <problem>")."""

    def __init__(self, source: str):
        self.source = source

    def fail(self, path: str, msg: str):
        if path.startswith("--"):  # a command-line option, not a key of the file
            raise SceneError(f"{path}: {msg}")
        raise SceneError(f"{self.source}: {path}: {msg}" if path else f"{self.source}: {msg}")

    def table(self, v, path) -> dict:
        if not isinstance(v, dict):
            self.fail(path, f"expected a table, got {_show(v)}")
        return v

    def keys(self, d: dict, allowed, path):
        for k in d:
            if k not in allowed:
                self.fail(
                    _join(path, k), f"unknown key; expected one of {', '.join(sorted(allowed))}"
                )

    def number(self, v, path, *, lo=None, hi=None, positive=False, bound=None, unit="") -> float:
        """A finite number; ``bound`` (b, factor): |v · factor| ≤ b, the sanity limit of an
        SI quantity written in a unit of ``factor`` SI units."""
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            self.fail(path, f"expected a number, got {_show(v)}")
        try:
            x = float(v)
        except OverflowError:
            self.fail(path, f"must be finite, got an integer of {len(str(v))} digits")
        if not math.isfinite(x):
            self.fail(path, f"must be finite, got {v!r}")
        if positive and not x > 0:
            self.fail(path, f"must be > 0, got {v!r}")
        if lo is not None and x < lo or hi is not None and x > hi:
            self.fail(path, f"must lie in [{lo}, {hi}], got {v!r}")
        if bound is not None:
            b, f = bound
            if abs(x * f) > b:
                u = f" ({x * f:.3g} {unit})" if f != 1 else ""
                self.fail(path, f"absurd value {v!r}{u}; must lie within ±{b:g} {unit}".rstrip())
        return x

    def integer(self, v, path, *, lo=None, hi=None) -> int:
        if isinstance(v, bool) or not isinstance(v, int):
            self.fail(path, f"expected an integer, got {_show(v)}")
        if lo is not None and v < lo or hi is not None and v > hi:
            rng = f">= {lo}" if hi is None else f"in {lo}..{hi}"
            self.fail(path, f"must be {rng}, got {_show(v)}")
        return int(v)

    def boolean(self, v, path) -> bool:
        if not isinstance(v, bool):
            self.fail(path, f"expected true or false, got {_show(v)}")
        return v

    def string(self, v, path, choices=None) -> str:
        if not isinstance(v, str):
            self.fail(path, f"expected a string, got {_show(v)}")
        if choices is not None and v not in choices:
            self.fail(path, f"unknown value {v!r}; expected one of {', '.join(choices)}")
        return v

    def vec(self, v, path, n=3, *, positive=False, bound=None, unit="") -> tuple:
        if not isinstance(v, list) or len(v) != n:
            self.fail(path, f"expected {n} numbers, got {_show(v)}")
        return tuple(
            self.number(x, f"{path}[{i}]", positive=positive, bound=bound, unit=unit)
            for i, x in enumerate(v)
        )

    def scale(self, v, path, *, bound=None, unit=""):
        if isinstance(v, list):
            return self.vec(v, path, positive=True, bound=bound, unit=unit)
        return self.number(v, path, positive=True, bound=bound, unit=unit)


def _show(v) -> str:
    """A short repr for messages (long or deeply nested values are abbreviated)."""
    import reprlib

    if isinstance(v, dict):
        return "a table"
    r = reprlib.Repr()
    r.maxlevel, r.maxlist, r.maxstring, r.maxother, r.maxlong = 3, 6, 60, 60, 40
    return r.repr(v)


def _join(path: str, key) -> str:
    if isinstance(key, int):
        return f"{path}[{key}]"
    return f"{path}.{key}" if path else str(key)


# --- the scene's parts --------------------------------------------------------------------
@dataclass
class PlaneSpec:
    """Half-space normal·x ≥ offset (a collision plane) with friction μ."""

    normal: tuple = (0.0, 0.0, 1.0)
    offset: float = 0.0
    friction: float = 0.5


@dataclass
class ColliderSpec:
    """A static or scripted collider (:meth:`opsim.World.add_collider`): a ``mesh`` file or
    a ``primitive`` table (``box`` with ``size``, ``sphere`` with ``radius``, ``capsule`` with
    ``radius`` and ``length``, ``plane`` with an optional ``size``), scaled by ``scale``,
    rotated by ``rotation`` (degrees about x, then y, then z), moved to ``position``; fixed, or
    moving with ``velocity`` / ``angular_velocity`` (rad/s), or along ``keyframes`` (a list of
    ``{time, position, rotation}`` tables, world times in s). Lengths and speeds in the
    scene's ``units``."""

    name: str = "collider"
    mesh: str | None = None
    primitive: dict | None = None
    up: str | None = None
    scale: float | tuple = 1.0
    rotation: tuple = (0.0, 0.0, 0.0)
    position: tuple = (0.0, 0.0, 0.0)
    friction: float = 0.5
    velocity: tuple | None = None
    angular_velocity: tuple | None = None
    keyframes: list | None = None


@dataclass
class RegionSpec:
    """A region of particles (world coordinates, after the body is placed): ``box``:
    min ≤ x ≤ max; ``plane``: (x − point)·normal ≥ 0 (the side the normal points to);
    ``sphere``: |x − center| ≤ radius."""

    region: str = "box"
    min: tuple | None = None
    max: tuple | None = None
    point: tuple | None = None
    normal: tuple | None = None
    center: tuple | None = None
    radius: float | None = None

    def select(self, x: np.ndarray) -> np.ndarray:
        eps = 1e-9
        if self.region == "box":
            return np.all((x >= np.array(self.min) - eps) & (x <= np.array(self.max) + eps), axis=1)
        if self.region == "plane":
            return (x - np.array(self.point)) @ np.array(self.normal) >= -eps
        return np.linalg.norm(x - np.array(self.center), axis=1) <= self.radius + eps

    def _scaled_region(self, f: float) -> dict:
        """The region's keys with its lengths multiplied by ``f``."""
        return dict(
            region=self.region,
            min=_mul(f, self.min),
            max=_mul(f, self.max),
            point=_mul(f, self.point),
            normal=self.normal,
            center=_mul(f, self.center),
            radius=None if self.radius is None else f * self.radius,
        )


def _mul(f: float, v):
    return None if v is None else tuple(f * float(x) for x in v)


@dataclass
class PinSpec(RegionSpec):
    """A region whose particles are pinned (world coordinates, after the body is placed).

    ``box``: min ≤ x ≤ max; ``plane``: (x − point)·normal ≥ 0 (the side the normal points
    to); ``sphere``: |x − center| ≤ radius.

    Motion (:meth:`opsim.World.pin_motion`), at most one of: ``velocity`` (units/s) with
    an optional ``angular_velocity`` (rad/s, about ``pivot``), or ``keyframes``, a list of
    ``[t, dx, dy, dz]`` or ``[t, dx, dy, dz, rx, ry, rz]``: at world time t the pinned
    particles are displaced by d (units) and rotated by (rx, ry, rz) (degrees about x, then
    y, then z) about ``pivot`` (default: their centroid at the start).
    """

    velocity: tuple | None = None
    angular_velocity: tuple | None = None
    keyframes: list | None = None
    pivot: tuple | None = None

    @property
    def moving(self) -> bool:
        return (
            self.velocity is not None or self.angular_velocity is not None or bool(self.keyframes)
        )

    def scaled(self, f: float) -> PinSpec:
        """The same region with its lengths multiplied by ``f`` (a unit conversion)."""
        if f == 1.0:
            return self
        return PinSpec(
            **self._scaled_region(f),
            velocity=_mul(f, self.velocity),
            angular_velocity=self.angular_velocity,
            keyframes=None
            if self.keyframes is None
            else [[k[0], *(f * x for x in k[1:4]), *k[4:]] for k in self.keyframes],
            pivot=_mul(f, self.pivot),
        )


@dataclass
class AttachmentSpec(RegionSpec):
    """Particles of ``body`` in a region (the keys of :class:`RegionSpec`, world
    coordinates) attached to ``to``: a collider's name (they move rigidly with it,
    :meth:`opsim.World.attach_to_collider`) or another body's (each is linked to the nearest
    particle of that body within ``reach`` — default 1.5 times the larger spacing — by a
    distance constraint of compliance ``compliance`` m/N, 0 hard; :meth:`opsim.World.attach`).
    """

    body: str = ""
    to: str = ""
    compliance: float = 0.0
    reach: float | None = None

    def scaled_region(self, f: float) -> RegionSpec:
        """The region with its lengths multiplied by ``f`` (a unit conversion)."""
        return RegionSpec(**self._scaled_region(f))


@dataclass
class BodySpec:
    """One body of a scene: its shape, sampling, solver settings, pins and initial motion.

    The shape (a ``mesh`` file, or a ``primitive`` table ``{kind = ..., params}``) is scaled
    by ``scale``, sampled in its own frame, then rotated by ``rotation`` (degrees about x,
    then y, then z) and moved by ``position``. Lengths (the mesh file's coordinates, the
    primitive's sizes, ``position``, ``spacing``, ``group_radius``, pin regions) and speeds
    are in ``units`` (default: the scene's); ``up`` is the mesh file's up axis (default: "y"
    for glTF, "z" otherwise).
    """

    name: str = "body"
    mesh: str | None = None
    primitive: dict | None = None
    units: str | None = None
    up: str | None = None
    repair: bool = False
    scale: float | tuple = 1.0
    rotation: tuple = (0.0, 0.0, 0.0)
    position: tuple = (0.0, 0.0, 0.0)
    velocity: tuple = (0.0, 0.0, 0.0)
    angular_velocity: tuple = (0.0, 0.0, 0.0)
    sampling: str = "lattice"
    spacing: float = 0.05
    density: float = 1000.0
    group_radius: float | None = None
    neighbors: str = "radius"
    k: int | None = None
    oriented: bool = True
    fit_ellipsoids: bool = True
    seed: int = 0
    alpha: float = 1.0
    mode: str = "rigid"
    beta: float = 0.0
    plasticity: dict | None = None
    pins: list = field(default_factory=list)
    #: {"E": Pa, "nu": -, "density": kg/m³ (overrides ``density``)}, or None: stiffness α
    material: dict | None = None
    skin: bool = True
    skin_k: int = 4
    color: tuple | None = None


@dataclass
class OutputSpec:
    """What :meth:`Scene.run` writes: frames per second of simulated time, and which files."""

    fps: float = 30.0
    glb: bool = True
    gltf_mode: str = "skin"
    npz: bool = True
    ply: bool = False
    mesh_sequence: str | None = None
    usd: bool = False
    preview: bool = True
    gif: bool = True
    strip_frames: int = 6
    gif_fps: float = 20.0
    preview_frames: int = 30
    size: tuple = (480, 360)
    elevation: float = 18.0
    azimuth: float = -62.0


@dataclass
class Scene:
    """A scene: settings, planes, bodies and outputs. Compare with ``==``.

    Lengths are in ``units`` ("m", "cm" or "mm"; a body may set its own), accelerations
    (``gravity``) in m/s², densities in kg/m³, whatever the units.
    """

    name: str = "scene"
    description: str = ""
    units: str = "m"
    dt: float = 1.0 / 60.0
    duration: float = 2.0
    iterations: int = 10
    gravity: tuple = (0.0, 0.0, -9.81)
    damping: float = 0.0
    solver: str = "jacobi"
    #: "physical" or "position-based"; None: physical when any body has a material
    integrator: str | None = None
    #: physical integrator's time scheme, "euler" (implicit) or "midpoint"; None: "euler"
    scheme: str | None = None
    planes: list = field(default_factory=list)
    bodies: list = field(default_factory=list)
    colliders: list = field(default_factory=list)
    #: particles attached to a collider or to another body (:class:`AttachmentSpec`)
    attachments: list = field(default_factory=list)
    #: particle–particle contact: enabled, friction (μ or [μ_s, μ_k]), restitution, passes
    contact: dict = field(default_factory=dict)
    output: OutputSpec = field(default_factory=OutputSpec)
    #: where the scene came from (a path or "builtin:NAME"); not part of equality
    source: str = field(default="<memory>", compare=False, repr=False)

    # --- reading ----------------------------------------------------------------------------
    @classmethod
    def load(cls, path_or_name) -> Scene:
        """Read a scene file, or a built-in scene by name (see :func:`builtin_names`)."""
        s = os.fspath(path_or_name)
        p = Path(s)
        if not p.is_file() and not s.endswith(".toml") and (_BUILTIN_DIR / f"{s}.toml").is_file():
            return load_builtin(s)
        if not p.is_file():
            names = ", ".join(builtin_names())
            raise FileNotFoundError(f"{s}: scene file not found (built-in scenes: {names})")
        try:
            text = p.read_text(encoding="utf-8")
        except UnicodeDecodeError as exc:
            raise SceneError(f"{s}: not a text file ({exc})") from None
        return cls.from_toml(text, source=s, base_dir=p.resolve().parent)

    @classmethod
    def from_toml(cls, text: str, *, source: str = "<string>", base_dir=None) -> Scene:
        """Parse TOML text; mesh paths are resolved against ``base_dir`` (default: cwd)."""
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise SceneError(f"{source}: invalid TOML ({exc})") from None
        except RecursionError:
            raise SceneError(
                f"{source}: invalid TOML (arrays or tables nested too deeply)"
            ) from None
        try:
            return cls.from_dict(data, source=source, base_dir=base_dir)
        except RecursionError:
            raise SceneError(f"{source}: values nested too deeply") from None

    @classmethod
    def from_dict(cls, data: dict, *, source: str = "<dict>", base_dir=None) -> Scene:
        """Scene from the dict a TOML file parses into (checked like a file)."""
        r = _Reader(source)
        base = Path(base_dir) if base_dir is not None else Path.cwd()
        d = r.table(data, "")
        r.keys(d, {f.name for f in fields(cls) if f.name != "source"}, "")
        sc = cls(source=source)
        if "name" in d:
            sc.name = r.string(d["name"], "name")
        if "description" in d:
            sc.description = r.string(d["description"], "description")
        if "units" in d:
            sc.units = r.string(d["units"], "units", tuple(UNITS))
        if "dt" in d:
            sc.dt = r.number(d["dt"], "dt", positive=True)
        if "duration" in d:
            sc.duration = r.number(d["duration"], "duration", lo=0.0)
        if "iterations" in d:
            sc.iterations = r.integer(d["iterations"], "iterations", lo=1)
        if "gravity" in d:
            sc.gravity = r.vec(d["gravity"], "gravity")
        if "damping" in d:
            sc.damping = r.number(d["damping"], "damping", lo=0.0)
        if "solver" in d:
            sc.solver = r.string(d["solver"], "solver", _SOLVERS)
        if "integrator" in d:
            sc.integrator = r.string(d["integrator"], "integrator", _INTEGRATORS)
        if "scheme" in d:
            sc.scheme = r.string(d["scheme"], "scheme", tuple(_SCHEMES))
        if "contact" in d:
            sc.contact = _parse_contact(r, d["contact"], "contact")
        for key, parse in (
            ("planes", _parse_plane),
            ("bodies", _parse_body),
            ("colliders", _parse_collider),
            ("attachments", _parse_attachment),
        ):
            if key in d:
                if not isinstance(d[key], list):
                    r.fail(key, f"expected an array of tables ([[{key}]]), got {_show(d[key])}")
                items = [parse(r, item, f"{key}[{i}]", base) for i, item in enumerate(d[key])]
                setattr(sc, key, items)
        if "output" in d:
            sc.output = _parse_output(r, d["output"], "output")
        names = [b.name for b in sc.bodies]
        for i, nm in enumerate(names):
            if nm in names[:i]:
                r.fail(f"bodies[{i}].name", f"duplicate body name {nm!r}")
        cnames = [c.name for c in sc.colliders]
        for i, a in enumerate(sc.attachments):
            if a.body not in names:
                r.fail(f"attachments[{i}].body", f"no body named {a.body!r}")
            if a.to in names and a.to in cnames:
                r.fail(f"attachments[{i}].to", f"{a.to!r} names both a body and a collider")
            if a.to not in names and a.to not in cnames:
                r.fail(f"attachments[{i}].to", f"no body or collider named {a.to!r}")
            if a.to in cnames and cnames.count(a.to) > 1:
                r.fail(f"attachments[{i}].to", f"{cnames.count(a.to)} colliders are named {a.to!r}")
            if a.to == a.body:
                r.fail(f"attachments[{i}].to", "a body cannot be attached to itself here")
        sc._check_integrator(r)
        return sc

    @property
    def resolved_integrator(self) -> str:
        """The integrator the scene runs: ``integrator``, or "physical" when any body has a
        material and "position-based" otherwise."""
        if self.integrator is not None:
            return self.integrator
        return "physical" if any(b.material for b in self.bodies) else "position-based"

    def _check_integrator(self, r: _Reader) -> None:
        """The physical integrator takes every body's stiffness from its material (α means
        nothing there); ``scheme`` is the physical integrator's."""
        if self.integrator is not None and self.integrator not in _INTEGRATORS:
            r.fail(
                "integrator",
                f"unknown value {self.integrator!r}; expected one of {', '.join(_INTEGRATORS)}",
            )
        if self.scheme is not None and self.scheme not in _SCHEMES:
            r.fail(
                "scheme", f"unknown value {self.scheme!r}; expected one of {', '.join(_SCHEMES)}"
            )
        physical = self.resolved_integrator == "physical"
        if self.scheme is not None and not physical:
            r.fail("scheme", "only for the physical integrator (integrator = 'physical')")
        if physical:
            for i, b in enumerate(self.bodies):
                if not b.material:
                    r.fail(
                        f"bodies[{i}]",
                        f"{b.name!r} has no material, and the physical integrator takes the "
                        "stiffness from one: give it material = {E = ..., nu = ..., density = ...} "
                        "or set integrator = 'position-based' (plain OP, stiffness alpha)",
                    )

    # --- writing ----------------------------------------------------------------------------
    def to_dict(self, base_dir=None) -> dict:
        """The TOML-ready dict (mesh paths relative to ``base_dir`` when given)."""
        out = {}
        for f in fields(self):
            if f.name in (
                "planes",
                "bodies",
                "colliders",
                "attachments",
                "contact",
                "output",
                "source",
            ):
                continue
            if getattr(self, f.name) is None:  # integrator, scheme: not set
                continue
            out[f.name] = _plain(getattr(self, f.name))
        out["planes"] = [_plain(asdict(p)) for p in self.planes]
        bodies = []
        for b in self.bodies:
            d = {k: _plain(v) for k, v in asdict(b).items() if v is not None and k != "pins"}
            if b.material:  # the stiffness comes from E: alpha is not written (nor allowed)
                d.pop("alpha", None)
            if b.mesh is not None and base_dir is not None:
                d["mesh"] = os.path.relpath(b.mesh, base_dir)
            d["pins"] = [
                {k: _plain(v) for k, v in asdict(p).items() if v is not None} for p in b.pins
            ]
            bodies.append(d)
        out["bodies"] = bodies
        if self.contact:
            out["contact"] = _plain(self.contact)
        if self.colliders:
            out["colliders"] = [_collider_dict(c, base_dir) for c in self.colliders]
        if self.attachments:
            out["attachments"] = [
                {k: _plain(v) for k, v in asdict(a).items() if v is not None}
                for a in self.attachments
            ]
        out["output"] = _plain(asdict(self.output))
        return out

    def to_toml(self, base_dir=None) -> str:
        import tomli_w

        head = f"# opsim scene {self.name!r}; keys are documented in docs/scenes.md\n"
        return head + tomli_w.dumps(self.to_dict(base_dir))

    def save(self, path) -> Path:
        """Write the scene as TOML (mesh paths relative to the file); returns the path."""
        p = Path(os.fspath(path))
        text = self.to_toml(base_dir=p.resolve().parent)
        _atomic_write(p, text.encode("utf-8"))
        return p

    def copy(self) -> Scene:
        return copy.deepcopy(self)

    # --- building and running ---------------------------------------------------------------
    def length_factor(self, body=None) -> float:
        """Metres per unit of the scene's lengths (of ``body``'s, when given)."""
        u = self.units if body is None or body.units is None else body.units
        if u not in UNITS:
            i = next((k for k, b in enumerate(self.bodies) if b is body), None)
            where = "units" if body is None or body.units is None else f"bodies[{i}].units"
            raise SceneError(
                f"{self.source}: {where}: unknown value {u!r}; expected one of {', '.join(UNITS)}"
            )
        return UNITS[u]

    def validate(self, *, duration: float | None = None, run: bool = True) -> None:
        """Check that the scene can be run: finite values within sane limits (lengths in SI
        after the unit conversion), at least one body and — with ``run`` — a bounded number
        of steps and frames over ``duration`` (default: the scene's). Raises
        :class:`SceneError` naming the key. :meth:`build` and :meth:`run` call it."""
        r = _Reader(self.source)
        F = self.length_factor()
        r.number(self.dt, "dt", lo=_DT[0], hi=_DT[1])
        r.number(self.output.fps, "output.fps", positive=True)
        if run:
            key = "duration" if duration is None else "--duration"
            dur = r.number(self.duration if duration is None else duration, key, lo=0.0)
            if dur / self.dt > _MAX_STEPS:
                r.fail(
                    key,
                    f"{dur:g} s at dt = {self.dt:g} s is {dur / self.dt:.3g} steps (at most "
                    f"{_MAX_STEPS:.0e}); shorten the duration or increase dt",
                )
            if dur * self.output.fps > _MAX_FRAMES:
                r.fail(
                    "output.fps",
                    f"{dur:g} s at {self.output.fps:g} frames/s is {dur * self.output.fps:.3g} "
                    f"frames (at most {_MAX_FRAMES:,}); lower fps or the duration",
                )
        r.integer(self.iterations, "iterations", lo=1, hi=100_000)
        r.vec(list(self.gravity), "gravity", bound=(_MAX_ACCEL, 1.0), unit="m/s²")
        r.number(self.damping, "damping", lo=0.0, hi=1e6)
        for i, p in enumerate(self.planes):
            r.number(p.offset, f"planes[{i}].offset", bound=(_MAX_COORD, F), unit="m")
            r.number(p.friction, f"planes[{i}].friction", lo=0.0, hi=1e3)
        if not self.bodies:
            r.fail("bodies", "the scene has no bodies; add a [[bodies]] table (docs/scenes.md)")
        for i, b in enumerate(self.bodies):
            path = f"bodies[{i}]"
            f = self.length_factor(b)
            for key, bound, unit in (
                ("position", (_MAX_COORD, f), "m"),
                ("velocity", (_MAX_SPEED, f), "m/s"),
                ("angular_velocity", (_MAX_SPEED, 1.0), "rad/s"),
            ):
                r.vec(list(getattr(b, key)), f"{path}.{key}", bound=bound, unit=unit)
            for key in ("spacing", "group_radius"):
                v = getattr(b, key)
                if v is None:
                    continue
                x = r.number(v, f"{path}.{key}", positive=True)
                if not _SPACING[0] <= x * f <= _SPACING[1]:
                    u = self.units if b.units is None else b.units
                    conv = f" {u} ({x * f:.3g} m)" if u != "m" else " m"
                    r.fail(
                        f"{path}.{key}",
                        f"must lie in [{_SPACING[0]:g}, {_SPACING[1]:g}] m, got {v!r}{conv}",
                    )
            r.number(b.density, f"{path}.density", positive=True, bound=(1e6, 1.0), unit="kg/m³")
            sc_ = list(b.scale) if isinstance(b.scale, (tuple, list)) else [b.scale]
            for s_ in sc_:
                r.number(s_, f"{path}.scale", lo=1e-6, hi=1e6)
            if b.primitive is not None:
                for key, v in b.primitive.items():
                    if key == "kind":
                        continue
                    for x in v if isinstance(v, (tuple, list)) else [v]:
                        r.number(
                            x,
                            f"{path}.primitive.{key}",
                            positive=True,
                            bound=(_MAX_COORD, f),
                            unit="m",
                        )
            if b.material is not None:
                _check_material(r, b.material, f"{path}.material")
            if b.k is not None:
                r.integer(b.k, f"{path}.k", lo=1, hi=1000)
            r.integer(b.seed, f"{path}.seed", lo=0, hi=2**63 - 1)
            for j, pin in enumerate(b.pins):
                pp = f"{path}.pins[{j}]"
                for key in ("min", "max", "point", "center"):
                    v = getattr(pin, key)
                    if v is not None:
                        r.vec(list(v), f"{pp}.{key}", bound=(_MAX_COORD, f), unit="m")
                if pin.radius is not None:
                    r.number(
                        pin.radius, f"{pp}.radius", positive=True, bound=(_MAX_COORD, f), unit="m"
                    )
                if pin.pivot is not None:
                    r.vec(list(pin.pivot), f"{pp}.pivot", bound=(_MAX_COORD, f), unit="m")
                if pin.velocity is not None:
                    r.vec(list(pin.velocity), f"{pp}.velocity", bound=(_MAX_SPEED, f), unit="m/s")
                if pin.angular_velocity is not None:
                    r.vec(
                        list(pin.angular_velocity),
                        f"{pp}.angular_velocity",
                        bound=(_MAX_SPEED, 1.0),
                        unit="rad/s",
                    )
                for n, k in enumerate(pin.keyframes or []):
                    kp = f"{pp}.keyframes[{n}]"
                    r.vec(list(k[1:4]), kp, bound=(_MAX_COORD, f), unit="m")
        for i, a in enumerate(self.attachments):
            f = self.length_factor()
            ap = f"attachments[{i}]"
            r.number(a.compliance, f"{ap}.compliance", lo=0.0, hi=1e6)
            if a.reach is not None:
                r.number(a.reach, f"{ap}.reach", positive=True, bound=(_MAX_COORD, f), unit="m")

    def build(self, *, threads: int = 0, repair: bool | None = None) -> BuiltScene:
        """Sample every body, make the world. ``repair`` overrides every body's ``repair``.

        Lengths are converted from the scene's (or the body's) ``units`` into metres: the
        world, and everything written out, is in SI units."""
        from .geometry import body_from_mesh, load_mesh, make_primitive, transformed
        from .skinning import Skin
        from .world import World

        self.validate(run=False)
        self._check_integrator(_Reader(self.source))
        integrator = self.resolved_integrator
        if (
            isinstance(threads, bool)
            or not isinstance(threads, int)
            or not (0 <= threads <= _MAX_THREADS)
        ):
            raise SceneError(f"threads: must be an integer in 0..{_MAX_THREADS}, got {threads!r}")
        F = self.length_factor()
        world = World(
            dt=self.dt,
            iterations=self.iterations,
            gravity=self.gravity,
            damping=self.damping,
            solver=self.solver,
            threads=threads,
            integrator=integrator,
            scheme=_SCHEMES[self.scheme or "euler"],
        )
        for p in self.planes:
            world.add_plane(p.normal, p.offset * F, p.friction)
        if self.contact:
            world.set_contact(**self.contact)
        for i, c in enumerate(self.colliders):
            _add_collider(world, c, F, f"{self.source}: colliders[{i}]")
        handles, skins, bodies, materials = [], [], [], []
        for i, b in enumerate(self.bodies):
            where = f"{self.source}: bodies[{i}]"
            f = self.length_factor(b)
            try:
                if b.mesh is not None:
                    mesh = load_mesh(b.mesh, repair=b.repair if repair is None else repair, up=b.up)
                else:
                    params = {
                        k: (list(v) if isinstance(v, tuple) else v)
                        for k, v in b.primitive.items()
                        if k != "kind"
                    }
                    mesh = make_primitive(b.primitive["kind"], **params)
            except FileNotFoundError as exc:
                raise FileNotFoundError(f"{where}.mesh: {exc}") from None
            except ValueError as exc:
                key = "mesh" if b.mesh is not None else "primitive"
                raise SceneError(f"{where}.{key}: {exc}") from None
            s = np.broadcast_to(np.asarray(b.scale, float), (3,)) * f
            across = float(np.max(mesh.extents)) * float(np.max(s)) / f  # in the body's units
            if not np.allclose(s, 1.0):
                mesh.apply_transform(np.diag([*s, 1.0]))
            mat = _material(b.material, b.density)
            try:
                body = body_from_mesh(
                    mesh,
                    spacing=b.spacing * f,
                    density=b.density if mat is None else mat.density,
                    group_radius=None if b.group_radius is None else b.group_radius * f,
                    neighbors=b.neighbors,
                    k=b.k,
                    oriented=b.oriented,
                    fit_ellipsoids=b.fit_ellipsoids,
                    sampling=b.sampling,
                    seed=b.seed,
                    mode=b.mode,
                    beta=b.beta,
                    alpha=b.alpha,
                    plasticity=_plasticity(b.plasticity),
                    name=b.mesh or b.name,
                )
            except ValueError as exc:
                msg = f"{where} ({b.name}): {exc}"
                if "increase the spacing" in str(exc):
                    msg += _unit_hint(self.units if b.units is None else b.units, across)
                raise SceneError(msg) from None
            body.name = b.name
            body = transformed(body, _rotation(b.rotation), np.asarray(b.position, float) * f)
            for j, pin in enumerate(b.pins):
                m = pin.scaled(f).select(body.positions)
                if not m.any():
                    raise SceneError(
                        f"{where}.pins[{j}]: the {pin.region} region selects no particle of {b.name!r}"
                    )
                body.pinned = body.pinned | m
            if mat is not None:
                body.material = mat  # World.add_body sets what it gives (Material.terms)
            try:
                with warnings.catch_warnings():
                    # the summary reports it (terms["oriented"]); a scene is not an API call
                    warnings.filterwarnings("ignore", ORIENTED_WARNING, UserWarning)
                    h = world.add_body(body)
            except ValueError as exc:
                if mat is None:
                    raise SceneError(f"{where} ({b.name}): {exc}") from None
                hint = (
                    "; the position-based integrator takes E through plain OP's alpha map, "
                    "which cannot reach a stiff material: use integrator = 'physical'"
                    if integrator == "position-based" and "alpha" in str(exc)
                    else ""
                )
                raise SceneError(f"{where}.material ({b.name}): {exc}{hint}") from None
            for j, pin in enumerate(b.pins):
                if pin.moving:
                    _pin_motion(world, h, pin.scaled(f), f"{where}.pins[{j}]")
            handles.append(h)
            bodies.append(body)
            materials.append(_material_report(world, h))
            skins.append(Skin.bind(_surface(body), world, handle=h, k=b.skin_k) if b.skin else None)
        # initial motion: v + ω × (x − centre of mass), particles spinning with ω
        v = world.velocities
        w = world.angular_velocities
        for b, h in zip(self.bodies, handles):
            x = world.positions[h.slice]
            m = h.body.masses
            com = (m[:, None] * x).sum(0) / m.sum()
            om = np.asarray(b.angular_velocity, float)
            vel = np.asarray(b.velocity, float) * self.length_factor(b)
            v[h.slice] = vel + np.cross(om, x - com)
            if b.oriented:
                w[h.slice] = om
            v[h.slice][h.body.pinned] = 0.0
        world.velocities = v
        world.angular_velocities = w
        for i, a in enumerate(self.attachments):
            _attach(self, world, handles, a, f"{self.source}: attachments[{i}]")
        return BuiltScene(self, world, handles, skins, bodies, materials)

    @property
    def steps_per_frame(self) -> int:
        return max(1, int(round(1.0 / (self.output.fps * self.dt))))

    def run(
        self,
        out_dir,
        *,
        progress: bool = True,
        duration: float | None = None,
        frames_ply: bool | None = None,
        mesh_sequence: str | None = None,
        gltf_mode: str | None = None,
        usd: bool | None = None,
        preview: bool | None = None,
        preview_frames: int | None = None,
        threads: int = 0,
        repair: bool | None = None,
        log=None,
    ) -> dict:
        """Simulate and write the outputs into ``out_dir``; returns the summary.

        Everything is written into a temporary folder first and moved into ``out_dir`` at the
        end, so a failure leaves no partial output. ``duration``, ``frames_ply`` (PLY
        sequence), ``mesh_sequence`` ("obj" or "ply"), ``gltf_mode`` ("skin" or "morph"),
        ``usd``, ``preview`` and ``preview_frames`` (frames in the GIF) override the scene's
        settings. ``progress`` shows progress bars (simulation, then preview) on stderr.
        """
        from . import export

        t0 = time.perf_counter()
        if duration is not None:
            try:
                duration = float(duration)
            except (TypeError, ValueError, OverflowError):
                raise SceneError(f"--duration: expected a number, got {duration!r}") from None
            if not (math.isfinite(duration) and duration >= 0):
                raise SceneError(f"--duration: must be finite and >= 0, got {duration!r}")
        dur = self.duration if duration is None else duration
        o = self.output
        seq = mesh_sequence if mesh_sequence is not None else o.mesh_sequence
        if seq is None and (o.ply if frames_ply is None else frames_ply):
            seq = "ply"
        if seq is not None and seq not in _SEQUENCES:
            raise SceneError(f"mesh_sequence: expected one of {', '.join(_SEQUENCES)}, got {seq!r}")
        mode = gltf_mode if gltf_mode is not None else o.gltf_mode
        if mode not in _GLTF_MODES:
            raise SceneError(f"gltf_mode: expected one of {', '.join(_GLTF_MODES)}, got {mode!r}")
        pf = o.preview_frames if preview_frames is None else preview_frames
        if isinstance(pf, bool) or not isinstance(pf, int) or not 1 <= pf <= 600:
            raise SceneError(f"preview_frames: must be an integer in 1..600, got {pf!r}")
        want_usd = o.usd if usd is None else usd
        if want_usd:
            try:
                import pxr  # noqa: F401
            except ImportError:
                raise SceneError(
                    "usd: needs the usd-core package (pip install usd-core, or opsim[usd])"
                ) from None
        out = Path(os.fspath(out_dir))
        if out.exists() and not out.is_dir():
            raise SceneError(f"{out}: exists and is not a folder")
        self.validate(duration=duration)
        built = self.build(threads=threads, repair=repair)
        t_build = time.perf_counter() - t0
        rec = built.simulate(dur, progress=progress)
        t_sim = rec["wall_time_s"]
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=".opsim-run-", dir=out.parent))
        try:
            t1 = time.perf_counter()
            files = []
            finite = rec["finite"]
            skinned = any(s is not None for s in built.skins)
            if o.npz:
                files.append(export.write_npz(tmp / "particles.npz", built, rec))
            if finite and o.glb and skinned:
                files.append(export.write_glb(tmp / "animation.glb", built, rec, mode=mode))
            if finite and seq is not None:
                files += export.write_mesh_sequence(tmp / "frames", built, rec, seq)
            if finite and want_usd and skinned:
                files.append(export.write_usd(tmp / "animation.usdc", built, rec))
            t_export = time.perf_counter() - t1
            t2 = time.perf_counter()
            if finite and (o.preview if preview is None else preview):
                files += export.write_previews(tmp, built, rec, max_frames=pf, progress=progress)
            t_preview = time.perf_counter() - t2
            summary = export.summary(built, rec, dur)
            summary["units"] = "m"
            summary["integrator"] = built.world.integrator
            if built.world.integrator == "physical":
                summary["scheme"] = built.world.scheme
                summary["acceleration"] = built.world.acceleration
                summary["rayleigh"] = list(built.world.rayleigh)  # (a0 1/s, a1 s)
            for entry, rep in zip(summary["bodies"], built.materials):
                entry["stiffness"] = rep
            summary["wall_time_s"] = {
                "build": round(t_build, 3),
                "simulate": round(t_sim, 3),
                "export": round(t_export, 3),
                "preview": round(t_preview, 3),
                "total": round(time.perf_counter() - t0, 3),
            }
            rel = [str(f.relative_to(tmp)) for f in files] + ["summary.json"]
            summary["files"] = rel
            export.write_json(tmp / "summary.json", summary)
            out.mkdir(parents=True, exist_ok=True)
            for name in rel:
                dst = out / name
                dst.parent.mkdir(parents=True, exist_ok=True)
                os.replace(tmp / name, dst)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        summary["out_dir"] = str(out)
        return summary


@dataclass
class BuiltScene:
    """A scene made into a world: ``world``, ``handles`` (one per body), ``skins`` (a
    :class:`opsim.skinning.Skin` or None per body) and the sampled ``bodies``."""

    scene: Scene
    world: object
    handles: list
    skins: list
    bodies: list
    #: per body, what sets its stiffness (:func:`_material_report`): for summary.json
    materials: list = field(default_factory=list)

    @property
    def dt(self) -> float:
        return self.scene.dt

    @property
    def duration(self) -> float:
        return self.scene.duration

    def colors(self) -> list:
        from .preview import PALETTE

        return [
            tuple(b.color) if b.color is not None else PALETTE[i % len(PALETTE)]
            for i, b in enumerate(self.scene.bodies)
        ]

    def simulate(self, duration: float | None = None, *, progress: bool = False) -> dict:
        """Step for ``duration`` s (default: the scene's), recording a frame every
        ``1 / output.fps`` s: returns times (F,), positions (F, N, 3), orientations (F, N, 4),
        velocities (F, N, 3), the skinned vertices per body [(F, V, 3) or None], ``finite`` and
        the wall time."""
        from tqdm import tqdm

        sc, w = self.scene, self.world
        dur = sc.duration if duration is None else float(duration)
        spf = sc.steps_per_frame
        nf = int(round(dur / (spf * sc.dt)))
        times, X, Q, V = [], [], [], []
        verts = [[] if s is not None else None for s in self.skins]

        def grab():
            times.append(w.time)
            X.append(w.positions)
            Q.append(w.orientations)
            V.append(w.velocities)
            for k, s in enumerate(self.skins):
                if s is not None:
                    verts[k].append(
                        s.deform(
                            X[-1][s.start : s.start + s.count], Q[-1][s.start : s.start + s.count]
                        )
                    )

        t0 = time.perf_counter()
        grab()
        finite = True
        bar = tqdm(
            total=nf * spf,
            unit="step",
            disable=not progress,
            desc=sc.name,
            leave=False,
            file=sys.stderr,
        )
        try:
            for _ in range(nf):
                w.step(spf)
                bar.update(spf)
                if not np.all(np.isfinite(w.positions)):
                    finite = False
                    break
                grab()
        finally:
            bar.close()
        wall = time.perf_counter() - t0
        return {
            "times": np.array(times),
            "positions": np.array(X),
            "orientations": np.array(Q),
            "velocities": np.array(V),
            "vertices": [None if v is None else np.array(v) for v in verts],
            "finite": finite and bool(np.all(np.isfinite(np.array(X)))),
            "steps": (len(times) - 1) * spf,
            "wall_time_s": wall,
        }


# --- parsing the parts ----------------------------------------------------------------------
def _parse_plane(r: _Reader, v, path, base) -> PlaneSpec:
    d = r.table(v, path)
    r.keys(d, {"normal", "offset", "friction"}, path)
    p = PlaneSpec()
    if "normal" in d:
        p.normal = r.vec(d["normal"], _join(path, "normal"))
        if np.linalg.norm(p.normal) == 0:
            r.fail(_join(path, "normal"), "must not be zero")
    if "offset" in d:
        p.offset = r.number(d["offset"], _join(path, "offset"))
    if "friction" in d:
        p.friction = r.number(d["friction"], _join(path, "friction"), lo=0.0)
    return p


_COLLIDER_PRIMITIVES = {
    "box": {"size"},
    "sphere": {"radius"},
    "capsule": {"radius", "length"},
    "plane": {"size"},
}


def _parse_contact(r: _Reader, v, path) -> dict:
    d = r.table(v, path)
    r.keys(d, {"enabled", "friction", "restitution", "passes"}, path)
    out = {}
    if "enabled" in d:
        out["enabled"] = r.boolean(d["enabled"], _join(path, "enabled"))
    if "friction" in d:
        f = d["friction"]
        if isinstance(f, list):
            if len(f) != 2:
                r.fail(_join(path, "friction"), f"expected μ or [μ_static, μ_kinetic], got {f}")
            out["friction"] = tuple(r.number(x, _join(path, "friction"), lo=0.0, hi=1e3) for x in f)
            if out["friction"][1] > out["friction"][0]:
                r.fail(_join(path, "friction"), "the kinetic coefficient exceeds the static one")
        else:
            out["friction"] = r.number(f, _join(path, "friction"), lo=0.0, hi=1e3)
    if "restitution" in d:
        out["restitution"] = r.number(d["restitution"], _join(path, "restitution"), lo=0.0, hi=1.0)
    if "passes" in d:
        out["passes"] = r.integer(d["passes"], _join(path, "passes"), lo=1, hi=64)
    return out


def _parse_collider(r: _Reader, v, path, base: Path) -> ColliderSpec:
    d = r.table(v, path)
    r.keys(d, {f.name for f in fields(ColliderSpec)}, path)
    c = ColliderSpec()
    j = lambda k: _join(path, k)  # noqa: E731
    if ("mesh" in d) == ("primitive" in d):
        r.fail(path, "give exactly one of mesh (a file) or primitive (box, sphere, capsule, plane)")
    if "name" in d:
        c.name = r.string(d["name"], j("name"))
    if "mesh" in d:
        c.mesh = str((base / r.string(d["mesh"], j("mesh"))).resolve())
    if "up" in d:
        c.up = r.string(d["up"], j("up"), _UP)
    if "primitive" in d:
        pd = r.table(d["primitive"], j("primitive"))
        jp = lambda k: _join(j("primitive"), k)  # noqa: E731
        kind = r.string(pd.get("kind"), jp("kind"), tuple(_COLLIDER_PRIMITIVES))
        r.keys(pd, {"kind", *_COLLIDER_PRIMITIVES[kind]}, j("primitive"))
        prim = {"kind": kind}
        for k, val in pd.items():
            if k == "size":
                n = 3 if kind == "box" else 2
                prim[k] = r.vec(val, jp(k), n, positive=True, bound=(_MAX_COORD, 1.0), unit="m")
            elif k != "kind":
                lo = {"length": 0.0}.get(k)
                prim[k] = r.number(
                    val, jp(k), lo=lo, positive=lo is None, bound=(_MAX_COORD, 1.0), unit="m"
                )
        for k in _COLLIDER_PRIMITIVES[kind] - {"size"} if kind != "box" else {"size"}:
            if k not in prim:
                r.fail(
                    jp(k),
                    f"missing (a {kind} needs {', '.join(sorted(_COLLIDER_PRIMITIVES[kind]))})",
                )
        c.primitive = prim
    if "scale" in d:
        c.scale = r.scale(d["scale"], j("scale"))
    for k in ("rotation", "position"):
        if k in d:
            setattr(c, k, r.vec(d[k], j(k)))
    for k in ("velocity", "angular_velocity"):
        if k in d:
            setattr(c, k, r.vec(d[k], j(k), bound=(_MAX_SPEED, 1.0)))
    if "friction" in d:
        c.friction = r.number(d["friction"], j("friction"), lo=0.0, hi=1e3)
    if "keyframes" in d:
        if "velocity" in d or "angular_velocity" in d:
            r.fail(j("keyframes"), "give either keyframes or velocity/angular_velocity")
        ks = d["keyframes"]
        if not isinstance(ks, list) or not ks:
            r.fail(j("keyframes"), f"expected a non-empty array of tables, got {_show(ks)}")
        c.keyframes = []
        for i, k in enumerate(ks):
            kp = _join(j("keyframes"), i)
            kd = r.table(k, kp)
            r.keys(kd, {"time", "position", "rotation"}, kp)
            if "time" not in kd:
                r.fail(_join(kp, "time"), "missing")
            frame = {"time": r.number(kd["time"], _join(kp, "time"))}
            frame["position"] = r.vec(kd.get("position", list(c.position)), _join(kp, "position"))
            frame["rotation"] = r.vec(kd.get("rotation", list(c.rotation)), _join(kp, "rotation"))
            if c.keyframes and frame["time"] <= c.keyframes[-1]["time"]:
                r.fail(_join(kp, "time"), "keyframe times must increase strictly")
            c.keyframes.append(frame)
    return c


def _collider_dict(c: ColliderSpec, base_dir) -> dict:
    d = {k: _plain(v) for k, v in asdict(c).items() if v is not None}
    if c.mesh is not None and base_dir is not None:
        d["mesh"] = os.path.relpath(c.mesh, base_dir)
    return d


def _collider_mesh(path, up):
    """A collider's surface: any mesh trimesh reads, open ones included (``load_mesh`` would
    insist on a solid), turned z-up like a body's mesh."""
    import trimesh

    from .geometry import mesh as _mesh

    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: mesh file not found")
    try:
        m = trimesh.load(str(p), force="mesh", process=True)
    except Exception as exc:  # parsers raise anything: report it as unreadable
        raise ValueError(f"{p}: cannot read mesh ({type(exc).__name__}: {exc})") from None
    if not isinstance(m, trimesh.Trimesh) or len(m.faces) == 0:
        raise ValueError(f"{p}: contains no triangles")
    if (up or _mesh.default_up(p)) == "y":
        m.apply_transform(_mesh._Y_UP_TO_Z_UP)
    return m


def _add_collider(world, c: ColliderSpec, F: float, where: str, t0: float = 0.0) -> None:
    """Put one collider into the world, lengths times ``F`` (metres per scene unit); ``t0``:
    the scene time at which the world's clock starts (a world rebuilt mid-run, as the viewer
    does): the collider is put where its motion has brought it by then."""
    from scipy.spatial.transform import Rotation

    quat = lambda deg: Rotation.from_euler("xyz", deg, degrees=True).as_quat()  # noqa: E731
    if c.mesh is not None:
        try:
            shape = _collider_mesh(c.mesh, c.up)
        except FileNotFoundError as exc:
            raise FileNotFoundError(f"{where}.mesh: {exc}") from None
        except ValueError as exc:
            raise SceneError(f"{where}.mesh: {exc}") from None
    else:
        shape = dict(c.primitive)
    scale = np.broadcast_to(np.asarray(c.scale, float), (3,)) * F
    position = np.asarray(c.position, float) * F
    rotation = quat(c.rotation)
    if c.keyframes is not None:
        frames = [
            (k["time"] - t0, np.asarray(k["position"]) * F, quat(k["rotation"]))
            for k in c.keyframes
        ]
    else:
        frames = None
        if t0:
            if c.velocity is not None:
                position = position + np.asarray(c.velocity, float) * F * t0
            if c.angular_velocity is not None:
                spin = Rotation.from_rotvec(np.asarray(c.angular_velocity, float) * t0)
                rotation = (spin * Rotation.from_quat(rotation)).as_quat()
    try:
        world.add_collider(
            shape,
            position=position,
            rotation=rotation,
            scale=scale if np.ptp(scale) > 0 else float(scale[0]),
            friction=c.friction,
            velocity=None if c.velocity is None else np.asarray(c.velocity) * F,
            angular_velocity=c.angular_velocity,
            keyframes=frames,
        )
    except ValueError as exc:
        raise SceneError(f"{where} ({c.name}): {exc}") from None


def _parse_pin(r: _Reader, v, path) -> PinSpec:
    d = r.table(v, path)
    region = r.string(d.get("region", "box"), _join(path, "region"), tuple(_REGIONS))
    need = _REGIONS[region]
    r.keys(d, {"region", *need, *_PIN_MOTION}, path)
    p = PinSpec(region=region)
    _parse_region(r, d, path, p, region, need)
    for k in ("velocity", "angular_velocity"):
        if k in d:
            setattr(p, k, r.vec(d[k], _join(path, k), bound=(_MAX_SPEED, 1.0)))
    if "pivot" in d:
        p.pivot = r.vec(d["pivot"], _join(path, "pivot"))
    if "keyframes" in d:
        kp = _join(path, "keyframes")
        if "velocity" in d or "angular_velocity" in d:
            r.fail(kp, "give either keyframes or velocity/angular_velocity")
        ks = d["keyframes"]
        if not isinstance(ks, list) or not ks:
            r.fail(kp, f"expected a non-empty array of [t, dx, dy, dz], got {_show(ks)}")
        p.keyframes = []
        for n, k in enumerate(ks):
            if not isinstance(k, list) or len(k) not in (4, 7):
                r.fail(
                    _join(kp, n),
                    f"expected [t, dx, dy, dz] or [t, dx, dy, dz, rx, ry, rz], got {_show(k)}",
                )
            row = [r.number(x, f"{_join(kp, n)}[{c}]") for c, x in enumerate(k)]
            if p.keyframes and row[0] <= p.keyframes[-1][0]:
                r.fail(_join(kp, n), "keyframe times must increase strictly")
            p.keyframes.append(row)
    return p


def _parse_region(r: _Reader, d: dict, path, p, region, need) -> None:
    """The region keys of a pin or an attachment into ``p``."""
    for k in need:
        if k not in d:
            r.fail(_join(path, k), f"missing (a {region} region needs {' and '.join(need)})")
        if k == "radius":
            p.radius = r.number(d[k], _join(path, k), positive=True)
        else:
            setattr(p, k, r.vec(d[k], _join(path, k)))
    if region == "box" and np.any(np.array(p.min) > np.array(p.max)):
        r.fail(_join(path, "max"), "must be >= min in every coordinate")
    if region == "plane" and np.linalg.norm(p.normal) == 0:
        r.fail(_join(path, "normal"), "must not be zero")


def _parse_attachment(r: _Reader, v, path, base) -> AttachmentSpec:
    d = r.table(v, path)
    region = r.string(d.get("region", "box"), _join(path, "region"), tuple(_REGIONS))
    need = _REGIONS[region]
    r.keys(d, {"body", "to", "region", "compliance", "reach", *need}, path)
    a = AttachmentSpec(region=region)
    for k in ("body", "to"):
        if k not in d:
            what = "a body" if k == "body" else "a body or a collider"
            r.fail(_join(path, k), f"missing (the name of {what})")
        setattr(a, k, r.string(d[k], _join(path, k)))
    _parse_region(r, d, path, a, region, need)
    if "compliance" in d:
        a.compliance = r.number(d["compliance"], _join(path, "compliance"), lo=0.0)
    if "reach" in d:
        a.reach = r.number(d["reach"], _join(path, "reach"), positive=True)
    return a


def _pin_motion(world, h, pin: PinSpec, where: str) -> None:
    """Give the pinned particles of ``pin`` (lengths already in metres) their motion."""
    from scipy.spatial.transform import Rotation

    idx = h.start + np.flatnonzero(pin.select(h.body.positions))
    if pin.keyframes:
        frames = [
            (
                k[0],
                k[1:4],
                Rotation.from_euler("xyz", k[4:7], degrees=True).as_quat() if len(k) == 7 else None,
            )
            for k in pin.keyframes
        ]
        kw = {"keyframes": frames}
    else:
        kw = {"velocity": pin.velocity, "angular_velocity": pin.angular_velocity}
    try:
        world.pin_motion(idx, pivot=pin.pivot, **kw)
    except ValueError as exc:
        raise SceneError(f"{where}: {exc}") from None


def _attach(scene, world, handles, a: AttachmentSpec, where: str) -> None:
    """Make one attachment (the bodies and colliders are in the world)."""
    from scipy.spatial import cKDTree

    names = [b.name for b in scene.bodies]
    i = names.index(a.body)
    h, F = handles[i], scene.length_factor()
    x = world.positions
    sel = a.scaled_region(F).select(x[h.slice])
    if not sel.any():
        raise SceneError(f"{where}: the {a.region} region selects no particle of {a.body!r}")
    idx = h.start + np.flatnonzero(sel)
    if a.to not in names:
        c = [cs.name for cs in scene.colliders].index(a.to)
        world.attach_to_collider(idx, c)
        return
    j = names.index(a.to)
    g = handles[j]
    spacing = max(scene.bodies[k].spacing * scene.length_factor(scene.bodies[k]) for k in (i, j))
    reach = 1.5 * spacing if a.reach is None else a.reach * F
    dist, near = cKDTree(x[g.slice]).query(x[idx], distance_upper_bound=reach)
    ok = np.isfinite(dist)
    if not ok.any():
        raise SceneError(
            f"{where}: no particle of {a.to!r} within {reach:.3g} m of the selected particles "
            f"of {a.body!r}; move the region or increase reach"
        )
    world.attach(idx[ok], g.start + near[ok], compliance=a.compliance)


def _parse_primitive(r: _Reader, v, path) -> dict:
    from .geometry.primitives import PRIMITIVES

    if isinstance(v, str):
        v = {"kind": v}
    d = r.table(v, path)
    if "kind" not in d:
        r.fail(_join(path, "kind"), f"missing; expected one of {', '.join(PRIMITIVES)}")
    kind = r.string(d["kind"], _join(path, "kind"), tuple(PRIMITIVES))
    defaults = PRIMITIVES[kind][1]
    r.keys(d, {"kind", *defaults}, path)
    out = {"kind": kind}
    for k, val in d.items():
        if k == "kind":
            continue
        if isinstance(defaults[k], list):
            out[k] = r.scale(val, _join(path, k))
        else:
            out[k] = r.number(val, _join(path, k), positive=True)
    return out


def _parse_body(r: _Reader, v, path, base: Path) -> BodySpec:
    d = r.table(v, path)
    r.keys(d, {f.name for f in fields(BodySpec)}, path)
    b = BodySpec()
    j = lambda k: _join(path, k)  # noqa: E731
    if ("mesh" in d) == ("primitive" in d):
        r.fail(path, "give exactly one of mesh (a file) or primitive (a built-in shape)")
    if "mesh" in d:
        b.mesh = str((base / r.string(d["mesh"], j("mesh"))).resolve())
    if "primitive" in d:
        b.primitive = _parse_primitive(r, d["primitive"], j("primitive"))
    if "units" in d:
        b.units = r.string(d["units"], j("units"), tuple(UNITS))
    if "up" in d:
        b.up = r.string(d["up"], j("up"), _UP)
        if b.mesh is None:
            r.fail(j("up"), "only for a mesh file (primitives are z-up)")
    for k in ("name",):
        if k in d:
            b.name = r.string(d[k], j(k))
    for k in ("repair", "oriented", "fit_ellipsoids", "skin"):
        if k in d:
            setattr(b, k, r.boolean(d[k], j(k)))
    if "scale" in d:
        b.scale = r.scale(d["scale"], j("scale"))
    for k in ("rotation", "position", "velocity", "angular_velocity"):
        if k in d:
            setattr(b, k, r.vec(d[k], j(k)))
    if "sampling" in d:
        b.sampling = r.string(d["sampling"], j("sampling"), _SAMPLINGS)
    if "neighbors" in d:
        b.neighbors = r.string(d["neighbors"], j("neighbors"), _NEIGHBORS)
    if "mode" in d:
        b.mode = r.string(d["mode"], j("mode"), _MODES)
    for k in ("spacing", "density", "group_radius"):
        if k in d:
            setattr(b, k, r.number(d[k], j(k), positive=True))
    for k in ("alpha", "beta"):
        if k in d:
            setattr(b, k, r.number(d[k], j(k), lo=0.0, hi=1.0))
    if "material" in d:
        if "alpha" in d:
            r.fail(
                j("alpha"),
                "give either alpha (plain OP's stiffness) or material (E, nu, density), not "
                "both: with a material the stiffness comes from E",
            )
        b.material = _parse_material(r, d["material"], j("material"))
    if "k" in d:
        b.k = r.integer(d["k"], j("k"), lo=1)
    if "seed" in d:
        b.seed = r.integer(d["seed"], j("seed"), lo=0)
    if "skin_k" in d:
        b.skin_k = r.integer(d["skin_k"], j("skin_k"), lo=1, hi=4)
    if "color" in d:
        b.color = r.vec(d["color"], j("color"))
        if not all(0 <= c <= 1 for c in b.color):
            r.fail(j("color"), f"components must lie in [0, 1], got {list(b.color)}")
    if "plasticity" in d:
        pd = r.table(d["plasticity"], j("plasticity"))
        r.keys(pd, {"yield", "creep", "max"}, j("plasticity"))
        b.plasticity = {
            k: r.number(pd[k], _join(j("plasticity"), k), lo=0.0)
            for k in ("yield", "creep", "max")
            if k in pd
        }
    if "pins" in d:
        if not isinstance(d["pins"], list):
            r.fail(
                j("pins"), f"expected an array of tables ([[bodies.pins]]), got {_show(d['pins'])}"
            )
        b.pins = [_parse_pin(r, p, f"{j('pins')}[{i}]") for i, p in enumerate(d["pins"])]
    return b


def _parse_material(r: _Reader, v, path) -> dict:
    """``{E = Pa, nu = -, density = kg/m³, damping_ratio = -}``: E required, ν 0 and the
    body's density when left out, no damping without ``damping_ratio`` (ζ of the body's first
    mode, :class:`opsim.Material`); checked like :class:`opsim.Material` checks them."""
    d = r.table(v, path)
    r.keys(d, set(_MATERIAL_KEYS), path)
    if "E" not in d:
        r.fail(_join(path, "E"), "missing (Young's modulus in Pa, e.g. E = 1e6 for rubber)")
    out = {k: r.number(d[k], _join(path, k)) for k in _MATERIAL_KEYS if k in d}
    _check_material(r, out, path)
    return out


def _check_material(r: _Reader, m: dict, path) -> None:
    """E, ν, density as :class:`opsim.Material` takes them (E > 0 and ≤ 1e12 Pa, −1 < ν < ½,
    density > 0 and ≤ 1e6 kg/m³), or a SceneError naming the key."""
    from .material import validate_elastic_constants

    if not isinstance(m, dict):
        r.fail(path, f"expected a table {{E, nu, density}}, got {_show(m)}")
    r.keys(m, set(_MATERIAL_KEYS), path)
    if "E" not in m:
        r.fail(_join(path, "E"), "missing (Young's modulus in Pa)")
    for k in m:
        r.number(m[k], _join(path, k))
    try:
        validate_elastic_constants(m["E"], m.get("nu", 0.0), m.get("density", 1.0))
    except ValueError as exc:
        key, _, msg = str(exc).partition(": ")
        key = key if key in _MATERIAL_KEYS else ""
        r.fail(_join(path, key) if key else path, msg or str(exc))
    r.number(m["E"], _join(path, "E"), bound=(_MAX_E, 1.0), unit="Pa")
    if "density" in m:
        r.number(
            m["density"], _join(path, "density"), positive=True, bound=(1e6, 1.0), unit="kg/m³"
        )
    if "damping_ratio" in m and not m["damping_ratio"] >= 0:
        r.fail(
            _join(path, "damping_ratio"),
            f"must be >= 0 (the damping ratio ζ of the first mode), got {_show(m['damping_ratio'])}",
        )


def _material(d: dict | None, density: float):
    """The :class:`opsim.Material` of a body's ``material`` table (None: none); its
    ``density`` overrides the body's."""
    if not d:
        return None
    from .material import Material

    return Material(
        E=d["E"],
        nu=d.get("nu", 0.0),
        density=d.get("density", density),
        damping_ratio=d.get("damping_ratio"),
    )


def _material_report(world, h) -> dict:
    """What sets body ``h``'s stiffness in ``world``: its material (E, ν, density) and what
    :meth:`opsim.Material.terms` gave it (k, the corrections c_μ, c_λ, λ, the stencil…; or α
    in a position-based world), or plain OP's α when it has none."""
    mat = h.body.material
    a = world.alpha[h.slice]
    if mat is None:
        return {"from": "alpha", "alpha": float(np.mean(a))}
    out = {"from": "material", "material": mat.to_dict()}
    if world.integrator == "physical":
        k = world.stiffness[h.group_start : h.group_start + h.group_count]
        out["k_1_s2"] = float(np.mean(k))
    else:
        out["alpha"] = float(np.mean(a))
    # what the material computed, recomputed from the body in the world (nothing is set)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", ORIENTED_WARNING, UserWarning)
        info = mat.terms(world, h).info
    out["terms"] = {k: v for k, v in info.items() if isinstance(v, (int, float, str, type(None)))}
    return out


def _parse_output(r: _Reader, v, path) -> OutputSpec:
    d = r.table(v, path)
    r.keys(d, {f.name for f in fields(OutputSpec)}, path)
    o = OutputSpec()
    j = lambda k: _join(path, k)  # noqa: E731
    for k in ("fps", "gif_fps"):
        if k in d:
            setattr(o, k, r.number(d[k], j(k), positive=True))
    for k in ("glb", "npz", "ply", "usd", "preview", "gif"):
        if k in d:
            setattr(o, k, r.boolean(d[k], j(k)))
    if "gltf_mode" in d:
        o.gltf_mode = r.string(d["gltf_mode"], j("gltf_mode"), _GLTF_MODES)
    if "mesh_sequence" in d:
        o.mesh_sequence = r.string(d["mesh_sequence"], j("mesh_sequence"), _SEQUENCES)
    if "strip_frames" in d:
        o.strip_frames = r.integer(d["strip_frames"], j("strip_frames"), lo=1, hi=24)
    if "preview_frames" in d:
        o.preview_frames = r.integer(d["preview_frames"], j("preview_frames"), lo=1, hi=600)
    if "size" in d:
        sz = r.vec(d["size"], j("size"), 2, positive=True)
        if any(int(x) != x or x < 64 or x > 4096 for x in sz):
            r.fail(j("size"), f"expected two integers in 64..4096 (pixels), got {list(d['size'])}")
        o.size = (int(sz[0]), int(sz[1]))
    for k in ("elevation", "azimuth"):
        if k in d:
            setattr(o, k, r.number(d[k], j(k)))
    return o


def _plain(v):
    if isinstance(v, tuple):
        return [_plain(x) for x in v]
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items() if x is not None}
    if isinstance(v, list):
        return [_plain(x) for x in v]
    return v


def _surface(body):
    """The body's surface mesh (``body.mesh``, or ``body.extra["mesh"]`` in older bodies)."""
    m = getattr(body, "mesh", None)
    if m is None:
        m = getattr(body, "extra", {}).get("mesh")
    return m


def _unit_hint(units: str, across: float) -> str:
    """A hint at the likely unit mistake when a body is far too large for its spacing."""
    f = UNITS[units]
    metres = across * f
    if metres < 5.0:
        return ""
    guesses = [u for u in ("mm", "cm") if UNITS[u] < f and 0.01 <= across * UNITS[u] <= 5.0]
    if not guesses:
        return ""
    u = guesses[0]
    also = f" (if in {_UNIT_NAMES[guesses[1]]}, units = '{guesses[1]}')" if len(guesses) > 1 else ""
    return (
        f"; the mesh is {across:.4g} units across ({metres:.4g} m in {_UNIT_NAMES[units]}): "
        f"if it is in {_UNIT_NAMES[u]}, set units = '{u}' in the scene (or on the body, or "
        f"opsim run --units {u}){also}"
    )


def _plasticity(d):
    if not d:
        return None
    from .body import Plasticity

    p = Plasticity()
    return Plasticity(
        yield_=d.get("yield", p.yield_), creep=d.get("creep", p.creep), max=d.get("max", p.max)
    )


def _rotation(deg) -> np.ndarray | None:
    if not any(deg):
        return None
    from scipy.spatial.transform import Rotation

    return Rotation.from_euler("xyz", deg, degrees=True).as_matrix()


def _atomic_write(path: Path, data: bytes):
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


# --- built-in scenes ------------------------------------------------------------------------
def builtin_names() -> list:
    """Names of the scenes shipped in the package (``opsim/scenes/*.toml``), default first."""
    names = sorted(p.stem for p in _BUILTIN_DIR.glob("*.toml"))
    if "default" in names:
        names.remove("default")
        names.insert(0, "default")
    return names


def load_builtin(name: str) -> Scene:
    """A built-in scene by name."""
    p = _BUILTIN_DIR / f"{name}.toml"
    if not p.is_file():
        raise ValueError(
            f"scene: no built-in scene {name!r}; built-in scenes: {', '.join(builtin_names())}"
        )
    sc = Scene.from_toml(
        p.read_text(encoding="utf-8"), source=f"builtin:{name}", base_dir=_BUILTIN_DIR
    )
    return sc

"""Interactive browser viewer for opsim scenes, built on viser (``opsim view``).

The viewer runs a scene in its own thread and serves a page that shows the skinned mesh, the
particles as their ellipsoids, the groups of a picked particle, planes, colliders and pins, with
controls for play / pause / step / reset, the scene, α (plain OP), the goal mode and β, a
material (Young's modulus E and Poisson's ratio ν through :class:`opsim.Material`, on the
physical integrator), iterations, dt and damping.
Drag the body to pull a particle; click a particle to pick it. See ``docs/viewer.md``.

>>> from opsim.viewer import serve            # doctest: +SKIP
>>> serve("default", port=8080)               # blocks until Ctrl+C   # doctest: +SKIP

Pieces:

- :mod:`opsim.viewer.sim` — :class:`Simulation`, the thread that owns the world.
- :mod:`opsim.viewer.app` — :class:`ViserRenderer`, scene nodes and GUI.
- :mod:`opsim.viewer.geometry` — ellipsoid instances, picking, energy (pure numpy).
- :mod:`opsim.viewer.scenes` — built-in scenes and scene files.
"""

from __future__ import annotations

import contextlib
import errno
import io
import ipaddress
import os
import signal
import socket
import sys
import threading

from .scenes import builtin_names, resolve
from .sim import Simulation

__all__ = ["Simulation", "Viewer", "builtin_names", "check_port", "free_port", "serve"]

LOOPBACK = "127.0.0.1"


def free_port(host: str = LOOPBACK) -> int:
    """A TCP port on ``host`` that is free right now."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def check_port(host: str, port: int) -> None:
    """Raise OSError with a suggestion when ``port`` cannot be bound on ``host``.

    (viser would silently move to the next port; the viewer insists on the one asked for.)
    """
    if not 0 <= int(port) <= 65535:
        raise ValueError(f"--port: must lie in 0..65535, got {port}")
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, int(port)))
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                raise OSError(
                    f"port {port} on {host} is already in use; try --port {free_port(host)}"
                ) from None
            if exc.errno in (errno.EADDRNOTAVAIL, errno.EAFNOSUPPORT) or isinstance(
                exc, socket.gaierror
            ):
                raise OSError(f"cannot bind host {host!r}: {exc.strerror}") from None
            if exc.errno == errno.EACCES:
                raise OSError(
                    f"no permission to bind port {port} on {host}; "
                    f"ports below 1024 need privileges, try --port {free_port(host)}"
                ) from None
            raise


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class Viewer:
    """A running viewer: a viser server and the simulation drawn into it.

    Parameters
    ----------
    scene : built-in scene name or scene file path.
    host, port : where to serve (127.0.0.1 by default: only this machine can connect).
    status_file : if given, rewritten with a JSON status about 5 times a second.
    fps : highest frame rate sent to the browser.
    paused : start paused.
    lite : cheaper rendering (no shadows, no image-based light) for software WebGL.
    """

    def __init__(
        self,
        scene: str = "default",
        *,
        host: str = LOOPBACK,
        port: int = 8080,
        status_file=None,
        fps: float = 30.0,
        paused: bool = False,
        lite: bool = False,
    ):
        import viser

        from .app import ViserRenderer

        names = builtin_names()
        resolve(scene)  # a bad scene name fails before a port is taken
        check_port(host, port)
        with contextlib.redirect_stdout(io.StringIO()):  # viser's banner: we print our own
            self.server = viser.ViserServer(host=host, port=int(port), verbose=False)
        try:
            actual = self.server.get_port()
            if int(port) != 0 and actual != int(port):  # lost a race for the port
                raise OSError(
                    f"port {port} on {host} is already in use; try --port {free_port(host)}"
                )
            self.port = actual
            self.host = host
            self.renderer = ViserRenderer(self.server, names, lite=lite)
            self.sim = Simulation(scene, renderer=self.renderer, status_file=status_file, fps=fps)
            if paused:
                self.sim.pause()
            shown = socket.gethostname() if host in ("0.0.0.0", "::") else host
            shown = f"[{shown}]" if ":" in shown else shown
            self.url = f"http://{shown}:{self.port}"
            self.sim.extra_status = {"url": self.url, "pid": os.getpid()}
            self.sim.extra_status["clients"] = 0
            self._count_clients()
        except BaseException:
            self.server.stop()
            raise

    def _count_clients(self) -> None:
        server, sim = self.server, self.sim

        def update(_client) -> None:
            sim.extra_status["clients"] = len(server.get_clients())

        server.on_client_connect(update)
        server.on_client_disconnect(update)

    def start(self) -> None:
        self.sim.start()

    def close(self) -> None:
        self.sim.stop()
        self.server.stop()


def serve(
    scene: str = "default",
    *,
    host: str = LOOPBACK,
    port: int = 8080,
    status_file=None,
    fps: float = 30.0,
    paused: bool = False,
    lite: bool = False,
    stop: threading.Event | None = None,
) -> int:
    """Run the viewer until Ctrl+C / SIGTERM (or until ``stop`` is set). Returns 0.

    Arguments as for :class:`Viewer`."""
    viewer = Viewer(
        scene, host=host, port=port, status_file=status_file, fps=fps, paused=paused, lite=lite
    )
    stop = stop or threading.Event()
    previous = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, lambda *_: stop.set())
    try:
        viewer.start()
        if not is_loopback(host):
            print(
                f"opsim view: warning: serving on {host}, reachable from other machines",
                file=sys.stderr,
            )
        print(
            f"opsim view: scene {viewer.sim.scene_name!r} at {viewer.url}  (Ctrl+C to stop)",
            flush=True,
        )
        while not stop.wait(0.5):
            pass
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        viewer.close()
    return 0

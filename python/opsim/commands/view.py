"""``opsim view``: the interactive browser viewer (see :mod:`opsim.viewer`)."""

from __future__ import annotations

import argparse


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "view",
        help="interactive browser viewer of a scene (viser)",
        description=(
            "Simulate a scene live and serve an interactive viewer in the browser: play, pause, "
            "step, reset, switch scenes, tune alpha / beta / iterations / dt / damping, pick "
            "and drag particles. Serves on 127.0.0.1 unless --host says otherwise."
        ),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument(
        "scene",
        nargs="?",
        default="default",
        help="built-in scene name or path of a .toml scene file",
    )
    p.add_argument("--port", type=int, default=8080, help="TCP port to serve on")
    p.add_argument(
        "--host",
        default="127.0.0.1",
        help="address to bind; anything but 127.0.0.1 exposes the viewer to other machines",
    )
    p.add_argument("--fps", type=float, default=30.0, help="highest frame rate sent to browsers")
    p.add_argument("--paused", action="store_true", help="start paused")
    p.add_argument(
        "--lite",
        action="store_true",
        help="cheaper rendering (no shadows, no image-based light) for software WebGL or slow "
        "machines",
    )
    p.add_argument(
        "--status-file",
        metavar="PATH",
        help="rewrite PATH with a JSON status (parameters, step count, timings) ~5 times a second",
    )
    p.add_argument("--list", action="store_true", help="list the built-in scenes and exit")
    p.set_defaults(func=run)


def run(args) -> int:
    from opsim.viewer import builtin_names, serve

    if args.list:
        print("\n".join(builtin_names()))
        return 0
    if not args.fps > 0:
        raise ValueError(f"--fps: must be > 0, got {args.fps}")
    return serve(
        args.scene,
        host=args.host,
        port=args.port,
        status_file=args.status_file,
        fps=args.fps,
        paused=args.paused,
        lite=args.lite,
    )

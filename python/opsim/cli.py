"""The ``opsim`` command line.

Each subcommand lives in its own module, which defines ``register(subparsers)``; heavy imports
happen inside the command functions so that ``opsim --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# (module, ...) — each module's register() adds one or more subcommands.
_COMMAND_MODULES = [
    "opsim.commands.run",
    "opsim.commands.verify",
    "opsim.commands.fem",
    "opsim.commands.calibrate",
    "opsim.commands.view",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="opsim",
        description="Shape Matching / Oriented Particles soft bodies: simulate, verify, compare with FEM.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in _COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    from .scene import SceneError

    try:
        return int(args.func(args) or 0)
    except SceneError as exc:  # a scene (or option) that cannot be run: one line, status 2
        print(f"opsim: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    except (ValueError, FileNotFoundError, OSError) as exc:
        print(f"opsim {args.command}: error: {exc}", file=sys.stderr)
        return 1


def _one_line(exc) -> str:
    return " ".join(str(exc).split())


if __name__ == "__main__":
    sys.exit(main())

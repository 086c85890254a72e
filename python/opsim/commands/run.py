"""``opsim run [SCENE] --out DIR``: simulate a scene and write its outputs.

SCENE is a scene file (TOML, see docs/scenes.md) or the name of a built-in scene
(``opsim run --list``); the default is the built-in ``default`` scene of ``make demo``.
Writes into DIR: ``animation.glb`` (skinned meshes, animated), ``particles.npz``,
``summary.json``, ``preview.png`` and ``preview.gif`` (and ``frames/frame_NNNN.ply`` with
``--frames-ply``), then prints what it wrote.
"""

from __future__ import annotations

import argparse
import sys


def register(sub) -> None:
    p = sub.add_parser(
        "run",
        help="simulate a scene (file or built-in name) and write animation, states, summary, preview",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "scene",
        nargs="?",
        default="default",
        help="scene file or built-in name (default: %(default)s)",
    )
    p.add_argument(
        "--out", "-o", default="out", metavar="DIR", help="output folder (default: %(default)s)"
    )
    p.add_argument(
        "--duration",
        type=float,
        default=None,
        metavar="S",
        help="simulated seconds (default: the scene's)",
    )
    p.add_argument(
        "--frames-ply", action="store_true", help="also write one PLY per frame into DIR/frames/"
    )
    p.add_argument("--no-preview", action="store_true", help="skip the PNG strip and GIF")
    p.add_argument(
        "--repair", action="store_true", help="try to repair meshes that are not watertight"
    )
    p.add_argument(
        "--threads", type=int, default=0, metavar="N", help="worker threads (0: all cores)"
    )
    p.add_argument("--quiet", "-q", action="store_true", help="no progress bar")
    p.add_argument("--list", action="store_true", help="list the built-in scenes and exit")
    p.set_defaults(func=main)


def main(args) -> int:
    from ..scene import Scene, builtin_names, load_builtin

    if args.list:
        for name in builtin_names():
            print(f"{name:16s} {load_builtin(name).description}")
        return 0
    if args.threads < 0:
        raise ValueError(f"--threads: must be >= 0, got {args.threads}")
    scene = Scene.load(args.scene)
    if not args.quiet:
        print(
            f"opsim run: scene {scene.name!r} ({scene.source}), {len(scene.bodies)} bodies",
            file=sys.stderr,
        )
    summary = scene.run(
        args.out,
        progress=not args.quiet,
        duration=args.duration,
        frames_ply=True if args.frames_ply else None,
        preview=False if args.no_preview else None,
        threads=args.threads,
        repair=True if args.repair else None,
    )
    _report(summary)
    return 0 if summary["finite"] else 1


def _size(n: int) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} GiB"


def _report(s: dict) -> None:
    from pathlib import Path

    out = Path(s["out_dir"])
    wt = s["wall_time_s"]
    low = s["lowest_point"]
    print(
        f"scene {s['scene']!r}: {s['frames']} frames over {s['duration_s']:.2f} s ({s['steps']} steps), "
        f"{s['particles']} particles, {s['groups']} groups; "
        f"simulated in {wt['simulate']:.2f} s ({s['steps_per_second']:.0f} steps/s), total {wt['total']:.2f} s"
    )
    if s["finite"]:
        print(
            f"finite: yes; lowest point z = {low['z']:.4f} m ({low['body']}, t = {low['time_s']:.2f} s)"
        )
    else:
        print(
            "finite: NO — the simulation blew up (NaN or inf); only the states and summary were written"
        )
    frames = [f for f in s["files"] if f.startswith("frames/")]
    print(f"wrote into {out}/:")
    for f in s["files"]:
        if f.startswith("frames/"):
            continue
        p = out / f
        print(f"  {str(p):40s} {_size(p.stat().st_size):>10s}")
    if frames:
        total = sum((out / f).stat().st_size for f in frames)
        print(f"  {str(out / 'frames') + '/':40s} {_size(total):>10s}  ({len(frames)} PLY files)")

"""``opsim run [SCENE] --out DIR``: simulate a scene and write its outputs.

SCENE is a scene file (TOML, see docs/scenes.md) or the name of a built-in scene
(``opsim run --list``); the default is the built-in ``default`` scene of ``make demo``.
Writes into DIR: ``animation.glb`` (the skinned meshes as a glTF skin, animated),
``particles.npz``, ``summary.json``, ``preview.png`` and ``preview.gif`` (and
``frames/frame_NNNN.obj|ply`` with ``--mesh-sequence``, ``animation.usdc`` with ``--usd``),
then prints what it wrote. A scene that cannot be run prints one line
``opsim: error: <file>: <key>: <problem>`` and exits with status 2; a simulation that blows up
exits with status 1.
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
        "--units",
        choices=("m", "cm", "mm"),
        default=None,
        help="length unit of the scene's lengths and meshes (default: the scene's units, m)",
    )
    p.add_argument(
        "--gltf-mode",
        choices=("skin", "morph"),
        default=None,
        help="animation.glb as a glTF skin (default) or one morph target per frame",
    )
    p.add_argument(
        "--mesh-sequence",
        choices=("obj", "ply"),
        default=None,
        help="also write the skinned meshes of every frame into DIR/frames/",
    )
    p.add_argument("--frames-ply", action="store_true", help="same as --mesh-sequence ply")
    p.add_argument("--usd", action="store_true", help="also write animation.usdc (needs usd-core)")
    p.add_argument("--no-preview", action="store_true", help="skip the PNG strip and GIF")
    p.add_argument(
        "--preview-frames",
        type=int,
        default=None,
        metavar="N",
        help="frames in preview.gif (default: the scene's output.preview_frames, 30)",
    )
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
    from ..scene import _MAX_THREADS, Scene, SceneError, builtin_names, load_builtin

    if args.list:
        for name in builtin_names():
            print(f"{name:16s} {load_builtin(name).description}")
        return 0
    if not 0 <= args.threads <= _MAX_THREADS:
        raise SceneError(f"--threads: must be in 0..{_MAX_THREADS}, got {args.threads}")
    if args.preview_frames is not None and not 1 <= args.preview_frames <= 600:
        raise SceneError(f"--preview-frames: must be in 1..600, got {args.preview_frames}")
    try:
        scene = Scene.load(args.scene)
        if args.units is not None:
            scene.units = args.units
        if not args.quiet:
            print(
                f"opsim run: scene {scene.name!r} ({scene.source}), {len(scene.bodies)} bodies",
                file=sys.stderr,
            )
        seq = args.mesh_sequence or ("ply" if args.frames_ply else None)
        summary = scene.run(
            args.out,
            progress=not args.quiet,
            duration=args.duration,
            mesh_sequence=seq,
            gltf_mode=args.gltf_mode,
            usd=True if args.usd else None,
            preview=False if args.no_preview else None,
            preview_frames=args.preview_frames,
            threads=args.threads,
            repair=True if args.repair else None,
        )
    except FileNotFoundError as exc:  # a scene or mesh file that is not there
        raise SceneError(str(exc)) from None
    except (OverflowError, RecursionError, MemoryError) as exc:
        raise SceneError(
            f"{args.scene}: cannot run this scene ({type(exc).__name__}: {exc})"
        ) from None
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
    if s["finite"] and low.get("z") is not None:
        print(
            f"finite: yes; lowest point z = {low['z']:.4f} m ({low['body']}, t = {low['time_s']:.2f} s)"
        )
    elif s["finite"]:
        print("finite: yes")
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
        kind = frames[0].rsplit(".", 1)[-1].upper()
        print(
            f"  {str(out / 'frames') + '/':40s} {_size(total):>10s}  ({len(frames)} {kind} files)"
        )

"""``opsim verify``: check the spring-frame model against Oriented Particles on random groups.

For every category of random group (rigid, oriented with arbitrary rest and current
orientations, nearly flat, flat, nearly collinear, collinear, inverted, ...), the model of
``docs/theory.md`` §4 — a rigid frame tied to the particles by zero-length springs, the ellipsoids'
volumes integrated by quadrature — is evaluated at OP's goal frame (c, R), and its equilibrium is
found independently by Newton's method on SO(3) × R³. The table shows, per category, the largest
net force |F|/(k M L) and torque |τ|/(k M L²) at OP's frame, the distance between the two
equilibria, and the goal-position difference; groups whose rotation is not unique (collinear,
without orientation) are counted and reported separately. The run is in Rust, in parallel.

Examples
--------
::

    opsim verify
    opsim verify --groups 100000 --seed 3 --json out/verify.json
    opsim verify --category collinear --category inverted

Exit status 0 when every check passes, 1 otherwise.
"""

from __future__ import annotations

import json
import time
from pathlib import Path


def _run(args) -> int:
    from .. import model

    t0 = time.perf_counter()
    res = model.verify(
        groups=args.groups,
        seed=args.seed,
        categories=args.category,
        quadrature_samples=args.quadrature_samples,
    )
    res["seconds"] = time.perf_counter() - t0
    print(model.format_table(res))
    print(f"({args.groups} groups per category, seed {args.seed}, {res['seconds']:.1f} s)")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        with open(args.json, "w") as f:
            json.dump(res, f, indent=2)
        print(f"wrote {args.json}")
    return 0 if res["passed"] else 1


def register(subparsers) -> None:
    """Add the ``verify`` command."""
    from ..model import CATEGORIES

    p = subparsers.add_parser(
        "verify",
        help="check the spring-frame model against OP on random groups",
        description=(
            "Evaluate the spring-frame model (rigid frame + zero-length springs, ellipsoid "
            "volumes by quadrature) at OP's frame and find its equilibrium independently, on "
            "many random groups per category."
        ),
    )
    p.add_argument(
        "--groups", type=int, default=10_000, help="random groups per category (default 10000)"
    )
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument(
        "--category",
        action="append",
        choices=CATEGORIES,
        default=None,
        help="only this category (repeatable; default: all)",
    )
    p.add_argument(
        "--quadrature-samples",
        type=int,
        default=None,
        help="random ellipsoids for the quadrature check (default: --groups)",
    )
    p.add_argument(
        "--json",
        metavar="PATH",
        default=None,
        help="also write the result as JSON (its folder is created if missing)",
    )
    p.set_defaults(func=_run)

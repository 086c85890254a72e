"""``opsim fem``: the FEM reference experiments (cantilever, stretch, twist) from the shell.

Examples
--------
::

    opsim fem cantilever --length 1 --width 0.05 --height 0.05 --E 1e6 --nu 0 --density 1000 \\
        --modes 3 --json
    opsim fem cantilever --length 1 --width 0.05 --height 0.05 --E 1e6 --nu 0.3 \\
        --tip-force 0.5 --nonlinear --json out.json
    opsim fem stretch --length 0.1 --width 0.02 --height 0.02 --E 1e6 --nu 0.3 --strain 0.01
    opsim fem twist --length 0.2 --width 0.02 --height 0.02 --E 1e6 --nu 0.3 --angle 0.05
    opsim fem cantilever --occupancy occ.npy --spacing 0.005 --E 1e6 --nu 0.3 --density 1000

The JSON object always has ``dofs`` and ``solve_seconds``; ``cantilever`` has
``tip_deflection`` (m, positive downward) and ``frequencies_hz``. The folder of ``--json PATH``
is created if missing. A linear (small-strain) solution whose largest displacement exceeds
10 % of the body's size is reported with a warning on stderr (and under ``warnings`` in the
JSON): linear elasticity is not valid there, ``--nonlinear`` is.
"""

from __future__ import annotations

import argparse
import json
import sys


def _common(p: argparse.ArgumentParser, density_default: float) -> None:
    geo = p.add_argument_group("geometry (a box, or a voxel occupancy)")
    geo.add_argument("--length", type=float, help="L along x, the beam axis (m)")
    geo.add_argument("--width", type=float, help="b along y (m)")
    geo.add_argument("--height", type=float, help="h along z, the gravity direction (m)")
    geo.add_argument(
        "--occupancy",
        metavar="NPY",
        help="voxel occupancy: a .npy boolean array occ[i,j,k] (instead of a box)",
    )
    geo.add_argument("--spacing", type=float, help="voxel cell side (m), with --occupancy")
    geo.add_argument(
        "--origin",
        type=float,
        nargs=3,
        default=(0.0, 0.0, 0.0),
        metavar=("X", "Y", "Z"),
        help="corner of voxel (0,0,0) (m)",
    )
    mat = p.add_argument_group("material")
    mat.add_argument("--E", type=float, required=True, help="Young's modulus (Pa)")
    mat.add_argument("--nu", type=float, required=True, help="Poisson's ratio (-1 < nu < 0.5)")
    mat.add_argument(
        "--density",
        type=float,
        default=density_default,
        help=f"density (kg/m^3), default {density_default:g}",
    )
    num = p.add_argument_group("discretisation")
    num.add_argument(
        "--order",
        type=int,
        choices=(1, 2),
        default=2,
        help="element order (default 2; linear tetrahedra lock in bending)",
    )
    num.add_argument(
        "--resolution",
        type=int,
        default=2,
        help="elements across the smaller section side (box only; default 2)",
    )
    num.add_argument("--cell", choices=("tet", "hex"), default="tet", help="element shape")
    num.add_argument(
        "--nonlinear",
        action="store_true",
        help="compressible Neo-Hookean, large deformation (Newton, load steps)",
    )
    num.add_argument("--load-steps", type=int, default=None, help="initial load steps")
    num.add_argument(
        "--solver",
        choices=("direct", "amg", "cg"),
        default="direct",
        help="linear solver (default direct)",
    )
    p.add_argument(
        "--json",
        nargs="?",
        const="-",
        default=None,
        metavar="PATH",
        help="write the result as JSON to PATH, or to stdout without PATH",
    )


def _domain(args):
    if args.occupancy is None:
        missing = [n for n in ("length", "width", "height") if getattr(args, n) is None]
        if missing:
            raise ValueError(f"give --{', --'.join(missing)} (or --occupancy with --spacing)")
        return None
    if args.spacing is None:
        raise ValueError("--occupancy needs --spacing")
    import numpy as np

    from opsim.fem import VoxelDomain

    occ = np.load(args.occupancy)
    return VoxelDomain(occ, args.spacing, origin=args.origin, cell=args.cell)


def _problem(args) -> dict:
    """The arguments every FEM problem takes: body, material and discretisation."""
    return dict(
        length=args.length,
        width=args.width,
        height=args.height,
        E=args.E,
        nu=args.nu,
        density=args.density,
        order=args.order,
        resolution=args.resolution,
        cell=args.cell,
        nonlinear=args.nonlinear,
        load_steps=args.load_steps,
        solver=args.solver,
        domain=_domain(args),
    )


#: Largest displacement, as a fraction of the body's size, that small-strain theory is
#: trusted with.
SMALL_STRAIN_LIMIT = 0.1


def large_displacement_warning(result) -> str | None:
    """A warning when a linear solution's largest displacement exceeds
    :data:`SMALL_STRAIN_LIMIT` of the body's largest extent, else None."""
    import numpy as np

    if getattr(result, "nonlinear", True) or getattr(result, "solution", None) is None:
        return None
    try:
        u = np.asarray(result.solution.u, float)
        p = np.asarray(result.solution.model.basis.mesh.p, float)
    except AttributeError:
        return None
    size = float(np.max(p.max(1) - p.min(1))) if p.size else 0.0
    disp = float(np.max(np.abs(u))) if u.size else 0.0
    if not (size > 0 and disp > SMALL_STRAIN_LIMIT * size):
        return None
    return (
        f"warning: the largest displacement, {disp:.4g} m, is {100 * disp / size:.0f}% of the "
        f"body's size ({size:.4g} m); linear (small-strain) elasticity is only valid for small "
        "displacements and rotations (say below 10%): rerun with --nonlinear (Neo-Hookean, "
        "large deformation) for a physical answer"
    )


def _emit(args, result, summary: str) -> int:
    from pathlib import Path

    data = result.to_dict()
    warning = large_displacement_warning(result)
    if warning:
        data["warnings"] = [warning]
    if args.json == "-":
        json.dump(data, sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        if args.json:
            Path(args.json).parent.mkdir(parents=True, exist_ok=True)
            with open(args.json, "w", encoding="utf-8") as fh:
                json.dump(data, fh, indent=2)
                fh.write("\n")
        print(summary)
        if args.json:
            print(f"wrote {args.json}")
    if warning:
        sys.stdout.flush()
        print(warning, file=sys.stderr)
    return 0


def _cmd_cantilever(args) -> int:
    from opsim import fem

    if args.load in ("tip", "both") and args.tip_force is None:
        raise ValueError(f"--load {args.load} needs --tip-force")
    r = fem.cantilever(
        **_problem(args),
        load=args.load,
        tip_force=args.tip_force,
        gravity=args.gravity,
        modes=args.modes,
    )
    lines = [
        f"cantilever ({r.load} load, {r.cell} P{r.order}, {r.dofs} DOFs"
        f"{', Neo-Hookean' if r.nonlinear else ''}): solved in {r.solve_seconds:.3f} s",
        f"  tip deflection      {r.tip_deflection:.6g} m (downward)",
    ]
    for key in ("euler_bernoulli", "timoshenko", "elastica"):
        if key in r.theory and r.theory[key]:
            lines.append(
                f"  {key:<19} {r.theory[key]:.6g} m "
                f"(FEM/theory = {r.tip_deflection / r.theory[key]:.5f})"
            )
    lines.append(f"  clamp reaction      {', '.join(f'{v:.4g}' for v in r.reaction_force)} N")
    if r.frequencies_hz:
        fr = ", ".join(f"{f:.5g} ({d})" for f, d in zip(r.frequencies_hz, r.mode_directions))
        lines.append(f"  frequencies (Hz)    {fr}")
        if "bending_frequencies_hz_z" in r.theory:
            lines.append(
                "  beam theory (Hz)    z: "
                + ", ".join(f"{f:.5g}" for f in r.theory["bending_frequencies_hz_z"])
                + "; y: "
                + ", ".join(f"{f:.5g}" for f in r.theory["bending_frequencies_hz_y"])
            )
    return _emit(args, r, "\n".join(lines))


def _cmd_stretch(args) -> int:
    from opsim import fem

    r = fem.stretch(**_problem(args), strain=args.strain, ends=args.ends)
    summary = "\n".join(
        [
            f"stretch ({r.ends} ends, {r.cell} P{r.order}, {r.dofs} DOFs"
            f"{', Neo-Hookean' if r.nonlinear else ''}): solved in {r.solve_seconds:.3f} s",
            f"  axial strain        {r.axial_strain:.6g}",
            f"  lateral strain y, z {r.lateral_strain_y:.6g}, {r.lateral_strain_z:.6g}",
            f"  effective nu        {r.effective_nu:.6g}",
            f"  nominal stress      {r.nominal_stress:.6g} Pa (theory, uniaxial: "
            f"{r.theory['nominal_stress']:.6g})",
            f"  effective E         {r.effective_E:.6g} Pa",
        ]
    )
    return _emit(args, r, summary)


def _cmd_twist(args) -> int:
    from opsim import fem

    if args.angle is not None and args.torque is not None:
        raise ValueError("give --angle or --torque, not both")
    r = fem.twist(**_problem(args), angle=args.angle, torque=args.torque)
    lines = [
        f"twist ({r.control} control, {r.cell} P{r.order}, {r.dofs} DOFs"
        f"{', Neo-Hookean' if r.nonlinear else ''}): solved in {r.solve_seconds:.3f} s",
        f"  end rotation        {r.end_rotation:.6g} rad",
        f"  torque              {r.torque:.6g} N m",
        f"  torsional stiffness {r.torsional_stiffness:.6g} N m^2",
    ]
    if r.theory:
        lines.append(f"  Saint-Venant GJ     {r.theory['GJ']:.6g} N m^2")
    return _emit(args, r, "\n".join(lines))


def register(subparsers) -> None:
    """Add the ``fem`` command with its ``cantilever``, ``stretch`` and ``twist`` actions."""
    p = subparsers.add_parser(
        "fem",
        help="FEM reference (scikit-fem): cantilever, stretch, twist",
        description="Finite-element reference solutions, verified against beam theory.",
    )
    sub = p.add_subparsers(dest="fem_command", metavar="EXPERIMENT")
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])

    c = sub.add_parser(
        "cantilever",
        help="clamped at x=0, own weight and/or tip force",
        description="Cantilever clamped at x_min; gravity along -z.",
    )
    _common(c, density_default=1000.0)
    c.add_argument(
        "--load",
        choices=("gravity", "tip", "both"),
        default=None,
        help="default: tip if --tip-force is given, else gravity",
    )
    c.add_argument(
        "--tip-force", type=float, default=None, help="downward force F at the free end (N)"
    )
    c.add_argument("--gravity", type=float, default=9.81, help="g (m/s^2), default 9.81")
    c.add_argument("--modes", type=int, default=0, help="also compute K lowest frequencies")
    c.set_defaults(func=_cmd_cantilever)

    s = sub.add_parser(
        "stretch",
        help="prescribed axial strain (negative: compression)",
        description="Move the x_max face by strain * L along x.",
    )
    _common(s, density_default=0.0)
    s.add_argument("--strain", type=float, default=0.01, help="axial strain (default 0.01)")
    s.add_argument(
        "--ends",
        choices=("free", "clamped"),
        default="free",
        help="free: uniaxial stress (patch test); clamped: gripped ends",
    )
    s.set_defaults(func=_cmd_stretch)

    t = sub.add_parser(
        "twist",
        help="twist the x_max face about the x axis",
        description="Clamp x_min; rotate x_max by --angle or load it by --torque.",
    )
    _common(t, density_default=0.0)
    t.add_argument("--angle", type=float, default=None, help="prescribed rotation (rad)")
    t.add_argument("--torque", type=float, default=None, help="applied torque (N m)")
    t.set_defaults(func=_cmd_twist)

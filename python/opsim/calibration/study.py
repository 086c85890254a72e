"""The calibration study: cases that the sweep (:mod:`.sweep`, dask) runs and the CLI reports.

Two kinds of case, both plain dicts so that they travel to dask workers and key the results
file:

* :func:`evaluate_case` — OP built through :class:`opsim.Material` (with the identified
  corrections) against FEM on one specimen: every measurement of :mod:`.fem_side`, with the
  relative errors;
* :func:`identify_case` — the identification (:func:`.identify.identify`) of (c_μ, c_λ) for
  one stencil, resolution and ν; :func:`corrections_table` turns a list of them into the
  rows of ``corrections.json`` that :class:`opsim.Material` reads.
"""

from __future__ import annotations

import time

from .fem_side import ALL, fem_measurements
from .op_side import op_measurements
from .specimen import Specimen

__all__ = ["evaluate_case", "identify_case", "corrections_table", "errors", "specimen_for"]


def specimen_for(case: dict) -> Specimen:
    """The specimen of a case: ``counts`` and ``spacing`` (and ``group_radius``), or
    ``across`` (a bar 6·across × across × across) and ``spacing``."""
    h = float(case.get("spacing", 0.01))
    counts = case.get("counts")
    if counts is None:
        a = int(case["across"])
        counts = (6 * a, a, a)
    return Specimen(tuple(int(c) for c in counts), h, case.get("group_radius"))


def errors(op: dict, fem: dict, names=ALL) -> dict:
    """OP/FEM − 1 per measurement; for ``nu_eff`` the difference OP − FEM."""
    out = {}
    for n in names:
        if n in op and n in fem:
            out[n] = float(op[n] - fem[n]) if n == "nu_eff" else float(op[n] / fem[n] - 1.0)
    return out


def _numbers(d: dict) -> dict:
    return {k: float(v) for k, v in d.items() if isinstance(v, (int, float))}


def evaluate_case(case: dict, cache_dir=None) -> dict:
    """OP (through :class:`opsim.Material`) against FEM for one case: keys ``E``, ``nu``,
    ``density`` and the specimen (:func:`specimen_for`); optional ``surface``,
    ``which`` (measurement names), ``fem_resolution`` and ``corrections`` ([c_μ, c_λ]
    instead of the identified table)."""
    from ..material import Material

    spec = specimen_for(case)
    E, nu, rho = float(case["E"]), float(case.get("nu", 0.0)), float(case.get("density", 1000))
    corr = case.get("corrections")
    mat = Material(
        E,
        nu,
        rho,
        surface=case.get("surface", "auto"),
        corrections=None if corr is None else tuple(corr),
    )
    which = tuple(case.get("which", ALL))
    t0 = time.perf_counter()
    op = op_measurements(spec, mat, which=which)
    t_op = time.perf_counter() - t0
    t0 = time.perf_counter()
    fem = fem_measurements(
        spec, E, nu, rho, resolution=case.get("fem_resolution"), which=which, cache_dir=cache_dir
    )
    t_fem = time.perf_counter() - t0
    return {
        "case": dict(case),
        "op": _numbers(op),
        "fem": _numbers(fem),
        "error": errors(op, fem, which),
        "nu_target_error": float(op["nu_eff"] - nu) if "nu_eff" in op else None,
        "parameters": mat.physical_parameters(
            spec.spacing, spec.group_radius, spec.across
        ).to_dict(),
        "op_seconds": t_op,
        "fem_seconds": t_fem,
        "fem_solve_seconds": float(sum(fem.get("seconds", {}).values())),
        "fem_dofs": fem.get("dofs", {}),
    }


def identify_case(case: dict, cache_dir=None) -> dict:
    """Identify (c_μ, c_λ) for one case (keys as :func:`evaluate_case`, plus
    ``measurements``: the names fitted)."""
    from .identify import DEFAULT_FIT, identify

    spec = specimen_for(case)
    t0 = time.perf_counter()
    r = identify(
        spec,
        float(case["E"]),
        float(case.get("nu", 0.0)),
        float(case.get("density", 1000)),
        measurements=tuple(case.get("measurements", DEFAULT_FIT)),
        surface=case.get("surface", "auto"),
        fem_resolution=case.get("fem_resolution"),
        cache_dir=cache_dir,
    )
    from ..material.formulation import resolve_surface

    out = r.to_dict()
    out.update(
        case=dict(case),
        members=spec.members,
        across=spec.across,
        surface=resolve_surface(case.get("surface", "auto"), spec.group_radius, spec.spacing),
        nu=float(case.get("nu", 0.0)),
        seconds=time.perf_counter() - t0,
    )
    return out


def corrections_table(results) -> dict:
    """``corrections.json`` content from :func:`identify_case` results."""
    table: dict = {}
    for r in results:
        if not r or "c_mu" not in r:
            continue
        key = f"{r['members']}/{r['surface']}"
        table.setdefault(key, []).append(
            {
                "across": r["across"],
                "nu": r["nu"],
                "c_mu": r["c_mu"],
                "c_lam": r["c_lam"],
                "residuals": r["residuals"],
            }
        )
    for rows in table.values():
        rows.sort(key=lambda r: (r["across"], r["nu"]))
    return table

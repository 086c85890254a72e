"""``opsim calibrate``: the oriented-particle model against FEM over a sweep of (E, ν).

Examples
--------
::

    opsim calibrate                                     # E 1e4 1e5 1e6 1e7 × ν 0 0.25 0.4
    opsim calibrate --E 1e5 --nu 0 --counts 16 3 3 --workers 1
    opsim calibrate --E 1e5 1e6 --nu 0 0.3 --out cal --json > cal-summary.json
    opsim calibrate --scheduler tcp://10.0.0.5:8786     # an existing dask cluster
    opsim calibrate --identify --E 1e5 --nu 0.25        # identify (c_mu, c_lam), then check

Every (E, ν) pair is one case, a bar of ``--counts`` particles of ``--spacing``, measured on
both sides by :func:`opsim.calibration.study.evaluate_case` (FEM results are cached on disk,
``--cache``). The cases run on a dask cluster (by default a local one, one process per core);
each finished case is appended to ``OUT/results.jsonl`` at once, so an interrupted run keeps
what it had and the same command resumes it (``--fresh`` starts over). At the end:
a table on stdout, ``OUT/calibration.json`` (every case, and the largest error per
measurement) and plots ``OUT/*.png``. The exit status is 1 if a case failed.

With ``--identify`` every case is first identified (:func:`opsim.calibration.study.identify_case`:
least squares of (c_μ, c_λ) over the gravity sag, the first frequency and ν_eff, with the
sensitivities), printed and written to ``OUT/identification.json`` and ``OUT/corrections.json``
(the format of the package's table); the evaluation then uses each case's own factors.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path

from opsim.calibration.plots import MEASUREMENTS, measurement_names

DEFAULT_E = (1e4, 1e5, 1e6, 1e7)
DEFAULT_NU = (0.0, 0.25, 0.4)

ERROR_DEFINITION = "relative error op/fem - 1, except nu_eff: absolute difference op - fem"


# --------------------------------------------------------------------------- argument types
def _finite(text: str) -> float:
    try:
        x = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(x):
        raise argparse.ArgumentTypeError(f"must be finite, got {text!r}")
    return x


def _positive(what: str):
    def parse(text: str) -> float:
        x = _finite(text)
        if x <= 0:
            raise argparse.ArgumentTypeError(f"{what} must be > 0, got {text!r}")
        return x

    parse.__name__ = what  # argparse names the type in some messages
    return parse


def _poisson(text: str) -> float:
    x = _finite(text)
    if not -1.0 < x < 0.5:
        raise argparse.ArgumentTypeError(
            f"Poisson's ratio must lie in (-1, 0.5) (0.5 is incompressible), got {text!r}"
        )
    return x


def _positive_int(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return n


def _unique(values) -> list:
    out = []
    for v in values:
        if v not in out:
            out.append(v)
    return out


# --------------------------------------------------------------------------- cases
def build_cases(args) -> list[dict]:
    """The case dicts of the sweep: ν outer, E inner, duplicates dropped."""
    spacing = float(args.spacing)
    radius = 1.75 * spacing if args.group_radius is None else float(args.group_radius)
    counts = [int(c) for c in args.counts]
    return [
        {
            "E": float(E),
            "nu": float(nu),
            "density": float(args.density),
            "counts": list(counts),
            "spacing": spacing,
            "group_radius": radius,
        }
        for nu in _unique(args.nu)
        for E in _unique(args.E)
    ]


_OPTION_OF_FIELD = {
    "counts": "--counts",
    "spacing": "--spacing",
    "group_radius": "--group-radius",
    "resolution": "--counts/--spacing/--group-radius",
}


def _check_specimen(case: dict) -> None:
    """ValueError naming the option when the bar cannot be calibrated (before any cluster)."""
    from opsim.calibration.specimen import Specimen

    try:
        Specimen(tuple(case["counts"]), case["spacing"], case["group_radius"])
    except ValueError as exc:
        msg = str(exc)
        field, _, rest = msg.partition(":")
        option = _OPTION_OF_FIELD.get(field.strip())
        raise ValueError(f"{option}:{rest}" if option else msg) from None


def _evaluate_function():
    """The function run for each case (a hook for the tests)."""
    from opsim.calibration.study import evaluate_case

    return evaluate_case


# --------------------------------------------------------------------------- summary
def _num(v):
    return v if isinstance(v, (int, float)) and not isinstance(v, bool) else float("nan")


def summarise(records: list[dict]) -> dict:
    """calibration.json: the study results of every case, the failures, and per measurement
    the largest |error| and the case it came from."""
    ok = [r["result"] for r in records if r.get("status") == "ok"]
    failed = [
        {"case": r["case"], "error": r.get("error", "")} for r in records if r.get("status") != "ok"
    ]
    names = measurement_names(ok)
    worst: dict[str, float | None] = {}
    where: dict[str, dict | None] = {}
    for m in names:
        best, at = None, None
        for r in ok:
            e = _num((r.get("error") or {}).get(m))
            if math.isfinite(e) and (best is None or abs(e) > best):
                best, at = abs(e), r.get("case")
        worst[m] = best
        where[m] = None if at is None else {"E": at.get("E"), "nu": at.get("nu")}
    return {
        "cases": ok,
        "failed": failed,
        "summary": {
            "n_cases": len(records),
            "n_ok": len(ok),
            "n_failed": len(failed),
            "max_abs_error": worst,
            "worst_case": where,
            "error_definition": ERROR_DEFINITION,
        },
    }


def _fmt_value(v) -> str:
    v = _num(v)
    return "nan" if not math.isfinite(v) else f"{v:.5g}"


def _fmt_error(m: str, e) -> str:
    e = _num(e)
    if not math.isfinite(e):
        return "nan"
    return f"{e:+.3g}" if m == "nu_eff" else f"{100 * e:+.2f} %"


def format_table(records: list[dict]) -> str:
    """The human-readable table: one block per case, one row per measurement."""
    ok = [r["result"] for r in records if r.get("status") == "ok"]
    names = measurement_names(ok)
    labels = {m: f"{m} ({MEASUREMENTS[m]})" if MEASUREMENTS.get(m) else m for m in names}
    w = max([len("measurement")] + [len(s) for s in labels.values()])
    head = f"{'E (Pa)':>9}  {'nu':>5}  {'measurement':<{w}}  {'OP':>12}  {'FEM':>12}  {'error':>10}"
    lines = [head, "-" * len(head)]
    for rec in records:
        case = rec.get("case") or {}
        first = f"{_num(case.get('E')):>9.3g}  {_num(case.get('nu')):>5.3g}"
        blank = " " * len(first)
        if rec.get("status") != "ok":
            lines.append(f"{first}  FAILED: {rec.get('error', '')}")
            continue
        r = rec["result"]
        for i, m in enumerate(names):
            op = (r.get("op") or {}).get(m)
            fem = (r.get("fem") or {}).get(m)
            err = (r.get("error") or {}).get(m)
            lines.append(
                f"{first if i == 0 else blank}  {labels[m]:<{w}}  {_fmt_value(op):>12}  "
                f"{_fmt_value(fem):>12}  {_fmt_error(m, err):>10}"
            )
    return "\n".join(lines)


def format_identification(records: list[dict]) -> str:
    """Table of identified factors: E, ν, c_μ, c_λ, residuals and sensitivities."""
    lines = [
        "identification (least squares over gravity sag, first frequency, nu_eff):",
        f"{'E (Pa)':>10} {'nu':>5} {'c_mu':>8} {'c_lam':>8}  residuals / "
        "sensitivity d r / d log c (c_mu, c_lam)",
    ]
    for rec in records:
        c = rec.get("case", {})
        if rec.get("status") != "ok":
            lines.append(
                f"{c.get('E', float('nan')):>10.3g} {c.get('nu', float('nan')):>5.2f} "
                f"FAILED: {rec.get('error')}"
            )
            continue
        r = rec["result"]
        parts = []
        for m, v in r["residuals"].items():
            s = r["sensitivity"][m]
            parts.append(f"{m} {v:+.1e} ({s['c_mu']:+.3f}, {s.get('c_lam', 0.0):+.3f})")
        lines.append(
            f"{c['E']:>10.3g} {c['nu']:>5.2f} {r['c_mu']:>8.4f} {r['c_lam']:>8.4f}  "
            + "; ".join(parts)
        )
    return "\n".join(lines)


def format_summary(doc: dict) -> str:
    s = doc["summary"]
    parts = [
        f"{m} {_fmt_error(m, v).replace('+', '') if v is not None else 'n/a'}"
        for m, v in s["max_abs_error"].items()
    ]
    text = f"max |error| over {s['n_ok']} case(s): " + (", ".join(parts) or "n/a")
    if s["n_failed"]:
        text += f"\n{s['n_failed']} case(s) failed (see calibration.json)"
    return text


# --------------------------------------------------------------------------- command
def _cmd_calibrate(args, parser: argparse.ArgumentParser) -> int:
    cases = build_cases(args)
    try:
        _check_specimen(cases[0])
        if args.scheduler is not None and args.workers is not None:
            raise ValueError("--workers: sets the local cluster's size; not with --scheduler")
    except ValueError as exc:
        parser.error(str(exc))  # exit status 2, like the argument checks

    from opsim.calibration.cache import atomic_write_text
    from opsim.calibration.sweep import run_sweep

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results_path = out / "results.jsonl"
    if args.fresh and results_path.exists():
        results_path.unlink()
    cache_dir = os.path.abspath(os.path.expanduser(args.cache)) if args.cache else None

    ident = None
    if args.identify:
        from opsim.calibration.study import corrections_table, identify_case

        try:
            ident = run_sweep(
                identify_case,
                cases,
                scheduler=args.scheduler,
                workers=args.workers,
                results_path=out / "identify.jsonl",
                progress=not args.no_progress,
                func_kwargs={"cache_dir": cache_dir},
            )
        except KeyboardInterrupt:
            print(
                "opsim calibrate: interrupted during the identification; finished cases are "
                f"kept in {out / 'identify.jsonl'}",
                file=sys.stderr,
            )
            return 130
        ok = [r["result"] for r in ident if r.get("status") == "ok"]
        atomic_write_text(out / "identification.json", json.dumps(ok, indent=2) + "\n")
        atomic_write_text(
            out / "corrections.json", json.dumps(corrections_table(ok), indent=1) + "\n"
        )
        report = sys.stderr if args.json else sys.stdout
        print(format_identification(ident), file=report)
        by_key = {json.dumps(r["case"], sort_keys=True): r for r in ok}
        for c in cases:
            r = by_key.get(json.dumps(c, sort_keys=True))
            if r is not None:
                c["corrections"] = [r["c_mu"], r["c_lam"]]

    try:
        records = run_sweep(
            _evaluate_function(),
            cases,
            scheduler=args.scheduler,
            workers=args.workers,
            results_path=results_path,
            progress=not args.no_progress,
            func_kwargs={"cache_dir": cache_dir},
        )
    except KeyboardInterrupt:
        from opsim.calibration.sweep import read_records

        n = sum(r.get("status") == "ok" for r in read_records(results_path).values())
        print(
            f"opsim calibrate: interrupted; {n} finished case(s) are kept in {results_path}, "
            "run the same command again to compute the rest",
            file=sys.stderr,
        )
        return 130
    doc = summarise(records)
    if ident is not None:
        doc["identification"] = [r.get("result", r) for r in ident]
    doc["settings"] = {k: v for k, v in cases[0].items() if k not in ("E", "nu")}
    text = json.dumps(doc, indent=2)
    atomic_write_text(out / "calibration.json", text + "\n")
    written = [out / "calibration.json", results_path]
    if not args.no_plots and doc["cases"]:
        from opsim.calibration.plots import write_plots

        written += write_plots(doc["cases"], out)

    report = sys.stderr if args.json else sys.stdout
    if args.json:
        sys.stdout.write(text + "\n")
    else:
        print(format_table(records))
        print(format_summary(doc))
    print("wrote " + ", ".join(str(p) for p in written), file=report)
    return 1 if doc["failed"] else 0


def register(subparsers) -> None:
    """Add the ``calibrate`` command."""
    p = subparsers.add_parser(
        "calibrate",
        help="compare the oriented-particle model with FEM over a sweep of E and nu",
        description=(
            "Measure a lattice bar and its continuum counterpart (FEM) for every (E, nu) pair: "
            "gravity and tip deflection, twist, effective E and nu, first frequency. Runs on "
            "dask (local processes, or --scheduler); resumes from OUT/results.jsonl."
        ),
    )
    mat = p.add_argument_group("material")
    mat.add_argument(
        "--E",
        type=_positive("Young's modulus (Pa)"),
        nargs="+",
        default=list(DEFAULT_E),
        metavar="PA",
        help="Young's moduli (Pa); default 1e4 1e5 1e6 1e7",
    )
    mat.add_argument(
        "--nu",
        type=_poisson,
        nargs="+",
        default=list(DEFAULT_NU),
        metavar="NU",
        help="Poisson's ratios, each in (-1, 0.5); default 0 0.25 0.4",
    )
    mat.add_argument(
        "--density",
        type=_positive("density (kg/m^3)"),
        default=1000.0,
        metavar="KG_M3",
        help="density (kg/m^3); default %(default)g",
    )
    geo = p.add_argument_group("specimen")
    geo.add_argument(
        "--spacing",
        type=_positive("spacing (m)"),
        default=0.01,
        metavar="M",
        help="particle spacing h (m); default %(default)g",
    )
    geo.add_argument(
        "--counts",
        type=_positive_int,
        nargs=3,
        default=[24, 4, 4],
        metavar=("NX", "NY", "NZ"),
        help="particles along x (the bar axis), y, z; default 24 4 4",
    )
    geo.add_argument(
        "--group-radius",
        type=_positive("group radius (m)"),
        default=None,
        metavar="M",
        help="group radius (m); default 1.75 * spacing (27-member groups)",
    )
    run = p.add_argument_group("execution")
    run.add_argument(
        "--scheduler",
        metavar="ADDR",
        default=None,
        help="address of a running dask scheduler, e.g. tcp://host:8786 "
        "(default: start a local cluster)",
    )
    run.add_argument(
        "--workers",
        type=_positive_int,
        default=None,
        metavar="N",
        help="processes of the local cluster (default: one per core, at most one per case)",
    )
    run.add_argument(
        "--cache",
        metavar="DIR",
        default=None,
        help="FEM result cache (default: $OPSIM_CACHE or ~/.cache/opsim/fem)",
    )
    run.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    out = p.add_argument_group("output")
    out.add_argument(
        "--out",
        metavar="DIR",
        default="calibration-out",
        help="folder for results.jsonl, calibration.json and the plots; default %(default)s",
    )
    out.add_argument(
        "--fresh",
        action="store_true",
        help="discard OUT/results.jsonl and compute every case again",
    )
    out.add_argument(
        "--json", action="store_true", help="print calibration.json to stdout instead of the table"
    )
    out.add_argument("--no-plots", action="store_true", help="do not draw the PNG plots")
    run.add_argument(
        "--identify",
        action="store_true",
        help="identify (c_mu, c_lam) for every case first and evaluate with them "
        "(default: the package's identified table)",
    )
    p.set_defaults(func=lambda args: _cmd_calibrate(args, p))

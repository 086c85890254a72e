"""Plots of a calibration sweep (matplotlib, Agg; no pyplot, no global state).

Input: the results of :func:`opsim.calibration.study.evaluate_case`, dicts with ``case``
(``E``, ``nu``, …), ``op``, ``fem`` and ``error`` (per measurement). Samples that share (E, ν)
— repeated runs, or cases differing in another parameter — are averaged, with the spread
(standard deviation) as error bars.
"""

from __future__ import annotations

import math
from collections import defaultdict
from pathlib import Path

import numpy as np

__all__ = [
    "comparison_figure",
    "errors_figure",
    "write_plots",
    "measurement_names",
    "MEASUREMENTS",
    "PLOTTED",
]

#: Measurements of a study result in display order, with units; other keys follow, sorted.
MEASUREMENTS = {
    "gravity_deflection": "m",
    "tip_deflection": "m",
    "twist_rotation": "rad",
    "E_eff": "Pa",
    "frequency_hz": "Hz",
    "nu_eff": "",
}

#: measurement → (file stem, label) of the comparison plots written by :func:`write_plots`.
PLOTTED = {
    "tip_deflection": ("tip_deflection", "tip deflection (m)"),
    "frequency_hz": ("frequency", "first bending frequency (Hz)"),
}


def measurement_names(results) -> list[str]:
    """The compared measurements (the keys of the results' ``error``): those of
    :data:`MEASUREMENTS` in its order, then the rest sorted. Other entries of ``op`` and
    ``fem`` (loads, iteration counts) are not measurements."""
    seen = set()
    for r in results:
        seen.update((r.get("error") or {}).keys())
    return [m for m in MEASUREMENTS if m in seen] + sorted(seen - set(MEASUREMENTS))


def _f(v) -> float:
    try:
        x = float(v)
    except (TypeError, ValueError):
        return math.nan
    return x


def _grouped(results, measurement):
    """{nu: (E, op mean, op std, fem mean, fem std, err mean, err std, n)} over the samples
    that have the measurement, sorted by E."""
    cells = defaultdict(list)
    for r in results:
        case = r.get("case") or {}
        E, nu = _f(case.get("E")), _f(case.get("nu"))
        if not (math.isfinite(E) and E > 0 and math.isfinite(nu)):
            continue
        op = _f((r.get("op") or {}).get(measurement))
        fem = _f((r.get("fem") or {}).get(measurement))
        err = _f((r.get("error") or {}).get(measurement))
        if any(math.isfinite(v) for v in (op, fem, err)):
            cells[(nu, E)].append((op, fem, err))
    out = defaultdict(list)
    for (nu, E), samples in sorted(cells.items()):
        a = np.asarray(samples, float)
        mean = np.array([np.nanmean(c) if np.isfinite(c).any() else np.nan for c in a.T])
        std = np.array([np.nanstd(c, ddof=1) if np.isfinite(c).sum() > 1 else 0.0 for c in a.T])
        out[nu].append((E, mean[0], std[0], mean[1], std[1], mean[2], std[2], len(a)))
    return {nu: np.asarray(rows, float) for nu, rows in sorted(out.items())}


def _log_x(ax, groups) -> None:
    """Log E axis; a single E gets a decade around it (matplotlib cannot autoscale one point
    on a log axis, nor an empty one)."""
    xs = [x for g in groups.values() for x in g[:, 0]]
    if not xs:
        return
    ax.set_xscale("log")
    lo, hi = min(xs), max(xs)
    if lo == hi:
        ax.set_xlim(lo / 3, hi * 3)


def _log_ok(values) -> bool:
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    return v.size > 0 and bool(np.all(v > 0))


def comparison_figure(results, measurement: str, label: str | None = None):
    """Two panels over E for each ν: OP (solid) and FEM (dashed) values, log-log; below, the
    relative error of OP in % (error bars: spread of several samples)."""
    from matplotlib.figure import Figure

    groups = _grouped(results, measurement)
    fig = Figure(figsize=(7.0, 6.5), layout="constrained")
    top, bottom = fig.subplots(2, 1, sharex=True, gridspec_kw={"height_ratios": (3, 2)})
    colours = [f"C{i}" for i in range(10)]
    many = any((g[:, 7] > 1).any() for g in groups.values())
    for i, (nu, g) in enumerate(groups.items()):
        c = colours[i % len(colours)]
        E = g[:, 0]
        if many:
            top.errorbar(
                E, g[:, 1], yerr=g[:, 2], fmt="o-", color=c, capsize=3, label=f"OP, ν = {nu:g}"
            )
            top.errorbar(
                E,
                g[:, 3],
                yerr=g[:, 4],
                fmt="s--",
                color=c,
                mfc="none",
                capsize=3,
                label=f"FEM, ν = {nu:g}",
            )
        else:
            top.plot(E, g[:, 1], "o-", color=c, label=f"OP, ν = {nu:g}")
            top.plot(E, g[:, 3], "s--", color=c, mfc="none", label=f"FEM, ν = {nu:g}")
        bottom.errorbar(
            E,
            100 * g[:, 5],
            yerr=100 * g[:, 6] if many else None,
            fmt="o-",
            color=c,
            capsize=3,
            label=f"ν = {nu:g}",
        )
    _log_x(top, groups)
    if _log_ok([v for g in groups.values() for v in np.r_[g[:, 1], g[:, 3]]]):
        top.set_yscale("log")
    top.set_ylabel(label or measurement)
    top.set_title(f"{label or measurement}: oriented particles vs FEM")
    top.grid(True, which="both", alpha=0.3)
    if groups:
        top.legend(fontsize="small", ncol=2)
    bottom.axhline(0.0, color="k", lw=0.8)
    bottom.set_xlabel("Young's modulus E (Pa)")
    bottom.set_ylabel("error OP/FEM − 1 (%)")
    bottom.grid(True, which="both", alpha=0.3)
    if not groups:
        top.text(
            0.5,
            0.5,
            f"no results for {measurement}",
            transform=top.transAxes,
            ha="center",
            va="center",
        )
    return fig


def errors_figure(results, measurements):
    """The error of every measurement over E, one panel each, a line per ν (relative, in %;
    ``nu_eff``: absolute difference)."""
    from matplotlib.figure import Figure

    n = max(1, len(measurements))
    cols = min(3, n)
    rows = math.ceil(n / cols)
    fig = Figure(figsize=(4.2 * cols, 3.2 * rows), layout="constrained")
    axes = np.atleast_1d(fig.subplots(rows, cols, squeeze=False)).ravel()
    for ax, m in zip(axes, measurements):
        scale, unit = (1.0, "abs. difference") if m == "nu_eff" else (100.0, "%")
        groups = _grouped(results, m)
        many = any((g[:, 7] > 1).any() for g in groups.values())
        for i, (nu, g) in enumerate(groups.items()):
            ax.errorbar(
                g[:, 0],
                scale * g[:, 5],
                yerr=scale * g[:, 6] if many else None,
                fmt="o-",
                color=f"C{i % 10}",
                capsize=3,
                label=f"ν = {nu:g}",
            )
        ax.axhline(0.0, color="k", lw=0.8)
        _log_x(ax, groups)
        ax.set_title(m)
        ax.set_xlabel("E (Pa)")
        ax.set_ylabel(f"error ({unit})")
        ax.grid(True, which="both", alpha=0.3)
        if groups:
            ax.legend(fontsize="x-small")
    for ax in axes[len(measurements) :]:
        ax.set_visible(False)
    return fig


def write_plots(results, out_dir, *, dpi: int = 120) -> list[Path]:
    """``tip_deflection.png``, ``frequency.png`` (:func:`comparison_figure`) and ``errors.png``
    (:func:`errors_figure`) in ``out_dir``; returns the paths written."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for m, (stem, label) in PLOTTED.items():
        fig = comparison_figure(results, m, label)
        path = out / f"{stem}.png"
        fig.savefig(path, dpi=dpi)
        written.append(path)
    names = measurement_names(results)
    if names:
        fig = errors_figure(results, names)
        path = out / "errors.png"
        fig.savefig(path, dpi=dpi)
        written.append(path)
    return written

"""Identification grid: (c_mu, c_lam) for 27-, 19- and 7-member stencils, 3-5 particles across,
nu in {0, 0.25, 0.4, 0.45}, on a dask LocalCluster; writes python/opsim/material/corrections.json.

Usage: .venv/bin/python benchmarks/calibration/identify_grid.py [--workers N] [--out DIR]
"""

import argparse
import json
from pathlib import Path

from opsim.calibration import study
from opsim.calibration.sweep import run_sweep

ROOT = Path(__file__).resolve().parents[2]


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "calibration"))
    p.add_argument("--cache", default=None)
    p.add_argument(
        "--radii",
        type=float,
        nargs="+",
        default=[1.75, 1.5, 1.0],
        help="group radii in units of the spacing (27, 19, 7 members)",
    )
    a = p.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    cases = [
        {
            "E": 1e5,
            "nu": nu,
            "density": 1000.0,
            "across": across,
            "spacing": 0.01,
            "group_radius": r * 0.01,
        }
        for r in a.radii
        for across in (4, 3, 5)
        for nu in (0.0, 0.25, 0.4, 0.45)
    ]
    res = run_sweep(
        study.identify_case,
        cases,
        workers=a.workers,
        results_path=out / "identify.jsonl",
        func_kwargs={"cache_dir": a.cache},
    )
    ok = [r["result"] for r in res if r.get("status") == "ok"]
    for r in res:
        if r.get("status") != "ok":
            print("FAILED", r["case"], r.get("error"))
    table = study.corrections_table(ok)
    (ROOT / "python" / "opsim" / "material" / "corrections.json").write_text(
        json.dumps(table, indent=1) + "\n"
    )
    for r in ok:
        print(
            f"{r['members']:3d} {r['surface']:5s} across {r['across']} nu {r['nu']:.2f}: "
            f"c_mu {r['c_mu']:.4f} c_lam {r['c_lam']:.4f} residuals {r['residuals']}"
        )
    print(f"{len(ok)}/{len(cases)} identified")


if __name__ == "__main__":
    main()

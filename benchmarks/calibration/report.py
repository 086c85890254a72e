"""Markdown tables of the calibration study from benchmarks/results/calibration/ (for
docs/calibration.md)."""

import json
from pathlib import Path

R = Path(__file__).resolve().parents[1] / "results" / "calibration"
NAMES = ["gravity_deflection", "frequency_hz", "tip_deflection", "twist_rotation", "E_eff"]
SHORT = {
    "gravity_deflection": "sag",
    "frequency_hz": "f₁",
    "tip_deflection": "tip load",
    "twist_rotation": "twist",
    "E_eff": "E (stretch)",
}


def identification():
    rows = [json.loads(line) for line in (R / "identify.jsonl").read_text().splitlines()]
    rows = sorted(
        (r["result"] for r in rows if r["status"] == "ok"),
        key=lambda r: (-r["members"], r["across"], r["nu"]),
    )
    print(
        "| members | across | ν | c_μ | c_λ | residual sag | residual f₁ | residual ν | "
        "∂sag/∂log c_μ | ∂sag/∂log c_λ | ∂ν/∂log c_λ |"
    )
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        s, res = r["sensitivity"], r["residuals"]
        print(
            f"| {r['members']} | {r['across']} | {r['nu']:.2f} | {r['c_mu']:.4f} | {r['c_lam']:.4f} | "
            f"{res['gravity_deflection']:+.1e} | {res['frequency_hz']:+.1e} | "
            f"{res['nu_eff']:+.1e} | {s['gravity_deflection']['c_mu']:+.3f} | "
            f"{s['gravity_deflection'].get('c_lam', 0):+.3f} | "
            f"{s['nu_eff'].get('c_lam', 0):+.3f} |"
        )


def evaluation(name):
    p = R / name / "calibration.json"
    if not p.exists():
        print(f"({name}: not run)")
        return
    doc = json.loads(p.read_text())
    print(f"\n**{name}**\n")
    print("| E (Pa) | ν | " + " | ".join(SHORT[n] for n in NAMES) + " | ν_eff − ν |")
    print("|---:|---:|" + "---:|" * (len(NAMES) + 1))
    for c in doc["cases"]:
        e = c["error"]
        cells = [f"{100 * e[n]:+.2f} %" if n in e else "—" for n in NAMES]
        nu_err = c.get("nu_target_error")
        print(
            f"| {c['case']['E']:.0e} | {c['case']['nu']:.2f} | "
            + " | ".join(cells)
            + f" | {nu_err:+.4f} |"
        )
    for f in doc.get("failed", []):
        print(f"| {f['case']['E']:.0e} | {f['case']['nu']:.2f} | failed: {f.get('error')} |")


if __name__ == "__main__":
    identification()
    for n in (
        "fit-24x4x4",
        "fit-18x3x3",
        "fit-30x5x5",
        "heldout-12x4x4",
        "heldout-24x4x6",
        "fit-24x4x4-19",
        "fit-24x4x4-7",
    ):
        evaluation(n)

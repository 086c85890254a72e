"""The physical solver's calibrated stiffness against iterations and dt (24x4x4 bar,
opsim.Material(1e5, 0.25)): steady sag under gravity by time stepping (with velocity damping,
which does not change the steady state), and the first frequency by free vibration (implicit
Euler's frequency shift undone by measure.implicit_euler_frequency). Writes
benchmarks/results/calibration/solver_invariance.json."""

import json
from pathlib import Path

import opsim
from opsim.calibration import op_side as ms
from opsim.calibration.specimen import Specimen

OUT = Path(__file__).resolve().parents[1] / "results" / "calibration" / "solver_invariance.json"


def main():
    spec = Specimen((24, 4, 4), 0.01)
    mat = opsim.Material(1e5, 0.25, 1000.0)
    tip = spec.layer(-1)
    w, _ = ms.build_world(spec, mat)
    static = ms.static_gravity(w, spec, 9.81)["deflection"]
    rows = []
    for n, dt in [(20, 1 / 60), (200, 1 / 60), (20, 1 / 30), (20, 1 / 120), (20, 1 / 240)]:
        w, _ = ms.build_world(spec, mat, gravity=9.81, dt=dt, iterations=n, damping=6.0)
        x0 = w.positions
        w.step(int(round(4.0 / dt)))
        sag = float(-(w.positions - x0)[tip, 2].mean())
        rows.append({"iterations": n, "dt": dt, "sag": sag, "vs_static": sag / static - 1})
        print(
            f"n {n:3d} dt 1/{round(1 / dt)}: sag {sag * 1e3:.4f} mm "
            f"({100 * (sag / static - 1):+.3f} % vs static solve)"
        )
    freq = []
    for dt in (1 / 30, 1 / 60, 1 / 120, 1 / 240):
        w, _ = ms.build_world(spec, mat)
        v = ms.free_vibration(w, spec, g=1e-3, f_guess=1.13, dt=dt, periods=4.0)
        freq.append({"dt": dt, "f_discrete": v["f_discrete"], "f_model": v["f_model"]})
        print(
            f"dt 1/{round(1 / dt)}: f discrete {v['f_discrete']:.4f} Hz, "
            f"model {v['f_model']:.4f} Hz"
        )
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps({"static_sag": static, "sag": rows, "frequency": freq}, indent=1))


if __name__ == "__main__":
    main()
